"""The algorithm registry (agents/core/registry.py): an algorithm registered from this file alone
trains, resumes and is analysed through the command line; the built-in three are registered."""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from agents.algorithms.crowdq import CrowdQ, CrowdQConfig, crowdq_network
from agents.core.registry import (
    AlgorithmSpec,
    algorithm,
    algorithm_of_run,
    algorithms,
    register_algorithm,
    unregister_algorithm,
)

# --- a toy algorithm: the crowd Q-learner updated by plain gradient descent instead of SCG ---

@dataclass(frozen=True)
class DescentConfig(CrowdQConfig):
    """The crowd Q-learner's settings, its replays minimised by plain gradient descent."""

    descent_rate: float = 0.05
    """Step size of each gradient-descent step."""
    descent_steps: int = 3
    """Gradient-descent steps per replay."""
    evaluation_steps: int = 50
    """Length of a greedy evaluation (short: a toy)."""


class GradientDescent:
    """A replay's minimiser: ``steps`` steps of size ``rate`` down the gradient."""

    def __init__(self, rate: float, steps: int):
        self.rate, self.steps = rate, steps

    def __call__(self, params, value_and_grad):
        initial, grads = value_and_grad(*params)
        loss = initial
        for _ in range(self.steps):
            params = [p - self.rate * g for p, g in zip(params, grads)]
            loss, grads = value_and_grad(*params)
        return SimpleNamespace(params=params, loss=loss, initial_loss=initial)


def descent_learner(task, config, seeds, device):
    return CrowdQ(config, list(seeds), task=task, network=crowdq_network(config, seeds, device),
                  optimiser=GradientDescent(config.descent_rate, config.descent_steps),
                  device=device)


DESCENT = AlgorithmSpec(
    word="toy-descent", algorithm="descentq", task="swingup", config=DescentConfig,
    learner=descent_learner, action_spaces=("discrete",),
    summary="a toy: the crowd Q-learner by gradient descent",
    flags=("descent_rate", "descent_steps", "steps_per_episode"))


@pytest.fixture
def descent():
    register_algorithm(DESCENT)
    yield DESCENT
    unregister_algorithm(DESCENT.word)


def _cli(*argv: str) -> int:
    from volatility.cli.main import main

    return main([str(a) for a in argv])


TRAIN = ["train", "toy-descent", "--ensemble-size", "2", "--seeds", "0-1",
         "--steps-per-episode", "50", "--descent-rate", "0.02", "--threads", "1",
         "--no-progress"]


def test_a_registered_toy_trains_resumes_and_is_analysed_through_the_cli(descent, tmp_path,
                                                                         capsys):
    straight, resumed = tmp_path / "straight", tmp_path / "resumed"
    assert _cli(*TRAIN, "--steps", "200", "--out", straight) == 0
    assert _cli(*TRAIN, "--steps", "100", "--out", resumed) == 0
    assert _cli(*TRAIN, "--steps", "200", "--out", resumed, "--resume") == 0
    names = sorted(p.name for p in straight.iterdir())
    assert names == ["swingup-descentq-e2-s0", "swingup-descentq-e2-s1"]
    meta = json.loads((straight / names[0] / "run.json").read_text())
    assert meta["algorithm"] == "descentq" and meta["status"] == "complete"
    assert meta["config"]["descent_rate"] == 0.02 and meta["config"]["descent_steps"] == 3
    import zarr

    for name in names:  # the extended runs are the straight ones, bit for bit
        a = zarr.open_group(str(straight / name / "checkpoints.zarr"), mode="r")
        b = zarr.open_group(str(resumed / name / "checkpoints.zarr"), mode="r")
        keys = sorted(a.array_keys())
        assert keys and keys == sorted(b.array_keys())
        for key in keys:
            np.testing.assert_array_equal(a[key][:], b[key][:])
    out = tmp_path / "analysis"
    assert _cli("analyze", straight, "--window", "all", "--out", out, "--threads", "1",
                "--no-progress") == 0
    assert (out / "volatility.nc").exists()
    capsys.readouterr()
    with pytest.raises(SystemExit):
        _cli("train", "--help")
    assert "--descent-rate" in capsys.readouterr().out


def test_a_toy_flag_is_refused_for_another_algorithm(descent, tmp_path, capsys):
    assert _cli("train", "swingup", "--descent-steps", "2", "--out", tmp_path) == 2
    assert "--descent-steps does not apply to swingup (it is a setting of toy-descent)" in \
        capsys.readouterr().err


def test_the_builtin_algorithms_are_registered():
    specs = algorithms()
    assert list(specs)[:3] == ["swingup", "swingup-pixels", "ddpg"]
    assert algorithm_of_run("gym", "ddpg") is specs["ddpg"]
    assert algorithm_of_run("swingup", "crowdq") is specs["swingup"]
    assert algorithm_of_run("gym", "sb3-sac") is None
    assert not specs["ddpg"].lockstep and specs["swingup"].lockstep
    with pytest.raises(ValueError, match="unknown algorithm 'qr-dqn'; known: swingup"):
        algorithm("qr-dqn")
    with pytest.raises(ValueError, match="already registered"):
        register_algorithm(dataclasses.replace(specs["swingup"], summary="another"))
    with pytest.raises(ValueError, match="not fields of"):
        register_algorithm(dataclasses.replace(DESCENT, word="x", flags=("no_such",)))


def test_train_flags_come_from_the_config_dataclasses():
    from volatility.cli.flags import options_for

    swingup, ddpg = options_for("swingup"), options_for("ddpg")
    assert swingup["scg_rule"].choices == ("nabney", "moller")
    assert "default 20" in swingup["scg_iterations"].help
    assert ddpg["combine"].choices == ("mean", "median") and ddpg["tau"].type is float
    assert "batch_size" not in swingup and "task.env_id" in ddpg
    assert options_for("swingup-pixels")["record_q"].type is bool
    # one flag for every algorithm that has the setting, its help naming each
    assert options_for("swingup")["epsilon"] is not None
    assert "swingup, swingup-pixels:" in options_for("swingup")["epsilon"].help


def test_memory_estimates_come_from_the_registry():
    from volatility.cli.train_memory import training_bytes

    config = CrowdQConfig(ensemble_size=4)
    assert training_bytes("swingup", config, 3) == 3 * 4 * ((5 + 1) * 20 + 21) * 16
    assert training_bytes("swingup", config, 3) == algorithm("swingup").memory(config, 3, None)
    torch.manual_seed(0)  # nothing random above


def _installed(root, value: str):
    """A distribution installed on a PYTHONPATH folder ``root`` declaring one algorithm entry
    point (what ``pip install`` of a package with that pyproject entry leaves)."""
    info = root / "toy_descent-0.1.dist-info"
    info.mkdir(parents=True)
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: toy-descent\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text(f"[crowd_volatility.algorithms]\ndescent = {value}\n")
    return root


def _shell(root, *argv: str):
    import os
    import subprocess
    import sys
    from pathlib import Path

    tests = Path(__file__).parent
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(root), str(tests)])}
    return subprocess.run([sys.executable, "-m", "volatility", *map(str, argv)],
                          capture_output=True, text=True, env=env, timeout=300)


def test_an_installed_entry_point_makes_an_algorithm_trainable_from_a_shell(tmp_path):
    # a fresh process (a shell's volatility train, a dask worker) knows the toy by its entry
    # point alone: this file registers nothing there
    root = _installed(tmp_path / "site", "test_registry:DESCENT")
    out = tmp_path / "runs"
    done = _shell(root, *TRAIN, "--steps", "100", "--out", out)
    assert done.returncode == 0, done.stderr
    meta = json.loads((out / "swingup-descentq-e2-s0" / "run.json").read_text())
    assert meta["algorithm"] == "descentq" and meta["status"] == "complete"
    assert _shell(root, "check", out).returncode == 0


def test_a_broken_entry_point_is_one_warning_line_and_the_rest_works(tmp_path):
    root = _installed(tmp_path / "site", "no_such_module_here:SPEC")
    done = _shell(root, "train", "--help")
    assert done.returncode == 0 and "--ensemble-size" in done.stdout
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("volatility: warning: the algorithm entry "
                                                   "point descent = no_such_module_here:SPEC "
                                                   "cannot be loaded")
    assert "uninstall" in lines[0] and "Traceback" not in done.stderr
