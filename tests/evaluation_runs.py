"""Runs written by hand in the documented format with evaluation records only (run.json and
evaluation.jsonl, no checkpoints), for the tests of the learning curves, their plots and figures."""

import json
from pathlib import Path

EVERY = 10_000
THRESHOLD = 1800.0


def write_run(root: Path, ensemble_size: int, seed: int, returns: list[float],
              every: int = EVERY, threshold: float = THRESHOLD, first: int | None = None,
              status: str = "complete") -> Path:
    """A minimal run in the documented format (run.json + evaluation.jsonl, no checkpoints)."""
    run = root / f"foreign-e{ensemble_size}-s{seed}"
    run.mkdir(parents=True)
    start = every if first is None else first
    lines = "".join(json.dumps({"episode": i + 1, "step": start + every * i, "update": 5 * (i + 1),
                                "return": r}) + "\n" for i, r in enumerate(returns))
    (run / "evaluation.jsonl").write_text(lines)
    meta = {"format": "crowd-volatility-run", "format_version": 1, "algorithm": "other",
            "task": "swingup", "seed": seed, "ensemble_size": ensemble_size, "status": status,
            "complete_updates": 1,
            "counts": {"evaluations": len(returns), "evaluation_bytes": len(lines.encode())},
            "config": {"solved_threshold": threshold}, "network": {}}
    (run / "run.json").write_text(json.dumps(meta))
    return run


# N_e = 1: seed 0 solves at 2e4 and forgets twice (800, 100 < 900); seed 1 solves at 4e4 and
# never forgets; seed 2 never solves. N_e = 3: seed 0 solves at 1e4; seed 1 has one evaluation
# fewer (ends at 4e4) and solves at 3e4, then forgets once (-500).
RETURNS = {
    (1, 0): [0, 1900, 800, 1850, 100],
    (1, 1): [100, 200, 300, 1800, 1900],
    (1, 2): [-100, 0, 500, 1000, 1700],
    (3, 0): [1800, 1800, 1900, 1900, 1900],
    (3, 1): [0, 1000, 1800, -500],
}


def write_runs(root: Path) -> Path:
    """The runs of :data:`RETURNS` below ``root``."""
    for (size, seed), returns in RETURNS.items():
        write_run(root, size, seed, returns)
    return root
