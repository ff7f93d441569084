"""docs/examples/cleanrl_dqn.py: the CleanRL-style DQN script runs end to end on a tiny budget
from an empty folder, `volatility analyze` reads what it recorded, recording adds at most 8
lines to it, and the same seed gives the same bits."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np

import volatility as vol
from volatility.cli.main import main

ROOT = Path(__file__).resolve().parent.parent
SCRIPT = ROOT / "docs" / "examples" / "cleanrl_dqn.py"
TINY = ["--total-timesteps", "1500", "--learning-starts", "500", "--train-frequency", "10",
        "--target-network-frequency", "100", "--batch-size", "32"]


def run_script(folder: Path) -> Path:
    folder.mkdir()
    done = subprocess.run([sys.executable, str(SCRIPT), *TINY], capture_output=True, text=True,
                          cwd=folder, env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert done.returncode == 0, done.stderr
    return folder / "runs" / "CartPole-v1__cleanrl_dqn__1" / "cartpole-v1-dqn-e1-s1"


def test_recording_adds_at_most_eight_lines():
    lines = SCRIPT.read_text().splitlines()
    added = [line for line in lines if line.rstrip().endswith("# record")]
    assert 1 <= len(added) <= 8, added
    assert any("agents.record(" in line for line in added)
    assert any("rec.update(" in line for line in added)
    assert SCRIPT.name in (ROOT / "docs" / "own-agent.md").read_text()


def test_the_cleanrl_example_runs_and_is_analysed(tmp_path, capsys):
    path = run_script(tmp_path / "first")
    run = vol.open_run(path)
    assert run.algorithm == "dqn" and run.decision_model.kind == "mlp"
    assert run.meta["decision_model"]["layers"] == [[4, 120], [120, 84], [84, 2]]
    assert run.complete_updates == 1 + len(range(510, 1500, 10))
    assert run.replay.sizes["transition"] == 1500
    out = tmp_path / "analysis"
    code = main(["analyze", str(path.parent), "--window", "all", "--out", str(out),
                 "--no-progress"])
    assert code == 0, capsys.readouterr()
    assert (out / "volatility.nc").is_file() and (out / "index.html").is_file()

    again = vol.open_run(run_script(tmp_path / "second"))  # same seed, same command
    for name in run.checkpoints.data_vars:
        np.testing.assert_array_equal(again.checkpoints[name].values,
                                      run.checkpoints[name].values)
