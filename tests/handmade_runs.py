"""Runs written by hand in the documented format, with zarr and json only (no code of this
package), for the tests of the data layer and the analysis."""

import json
import math
import warnings
from pathlib import Path

import numpy as np
import zarr

SCALES = [2.2, 6.0, math.pi, 14.0, 1.0]
ACTIONS = [-1.0, 0.0, 1.0]


def network_description(layers, action_input=True):
    names = ["x", "x_dot", "theta", "theta_dot"] + (["action"] if action_input else [])
    return {"kind": "mlp", "layers": layers, "activation": "tanh",
            "parameter_names": [f"{k}{i}" for i in range(len(layers)) for k in "wb"],
            "inputs": [{"name": n, "scale": s} for n, s in zip(names, SCALES)],
            "action_input": action_input, "actions": ACTIONS, "output": "q"}


def write_run(root: Path, name: str, *, steps, evaluations=(), members=2, layers=((5, 6), (6, 1)),
              action_input=True, complete_updates=None, status="complete", threshold=100.0,
              seed=0, extra_updates=0) -> Path:
    """A run directory written with zarr and json only; ``extra_updates`` beyond the counts."""
    run = root / name
    run.mkdir(parents=True)
    rng = np.random.default_rng(seed)
    steps = np.asarray(steps, dtype=np.int64)
    n_held = len(steps) + extra_updates
    group = zarr.open_group(run / "checkpoints.zarr", mode="w", zarr_format=3)
    n_layers = len(layers)
    for i, (fan_in, fan_out) in enumerate(layers):
        unit = "output" if i == n_layers - 1 else f"hidden{i}"
        fan = "input" if i == 0 else f"hidden{i - 1}"
        for kind, shape, dims in (("w", (fan_in, fan_out), [fan, unit]), ("b", (fan_out,), [unit])):
            values = rng.normal(size=(n_held, members, *shape)).astype(np.float32)
            group.create_array(f"{kind}{i}", data=values, chunks=(50, members, *shape),
                               config={"write_empty_chunks": True},
                               dimension_names=["update", "member", *dims],
                               attributes={"coordinates": "step episode replay"})
    all_steps = np.concatenate([steps, steps[-1] + 100 * np.arange(1, extra_updates + 1)])
    for coord, values in (("update", np.arange(n_held)), ("step", all_steps),
                          ("episode", all_steps // 100), ("replay", np.zeros(n_held))):
        group.create_array(coord, data=values.astype(np.int64), dimension_names=["update"],
                           config={"write_empty_chunks": True})
    with warnings.catch_warnings():  # zarr 3: consolidated metadata is not in its v3 spec yet
        warnings.simplefilter("ignore", UserWarning)
        zarr.consolidate_metadata(run / "checkpoints.zarr")
    lines = "".join(json.dumps(e) + "\n" for e in evaluations)
    (run / "evaluation.jsonl").write_text(lines)
    meta = {"format": "crowd-volatility-run", "format_version": 1, "algorithm": "handmade",
            "task": "swingup", "seed": seed, "ensemble_size": members, "status": status,
            "complete_updates": len(steps) if complete_updates is None else complete_updates,
            "counts": {"updates": len(steps), "evaluations": len(evaluations),
                       "evaluation_bytes": len(lines.encode())},
            "config": {"solved_threshold": threshold, "ensemble_size": members},
            "network": network_description([list(x) for x in layers], action_input),
            "environment": {"state_variables": ["x", "x_dot", "theta", "theta_dot"]}}
    (run / "run.json").write_text(json.dumps(meta))
    return run


def evaluation(step, update, ret, threshold=100.0):
    return {"step": step, "update": update, "return": ret, "first_up_step": -1,
            "solved": ret >= threshold}
