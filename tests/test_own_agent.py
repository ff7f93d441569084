"""docs/own-agent.md: a user's own torch Q-network, recorded with the public writer, analysed by
every `volatility` command, with Q read back exactly as the user's network computes it."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import xarray as xr

import volatility as vol

ROOT = Path(__file__).resolve().parent.parent
SCRIPT = ROOT / "docs" / "examples" / "own_agent.py"


@pytest.fixture(scope="module")
def own_run(tmp_path_factory) -> Path:
    run = tmp_path_factory.mktemp("own") / "runs" / "swingup-mydqn-e1-s0"
    done = subprocess.run([sys.executable, str(SCRIPT), str(run), "2000"], capture_output=True,
                          text=True, cwd=ROOT)
    assert done.returncode == 0, done.stderr
    return run


def volatility_cli(*args, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "volatility", *map(str, args)],
                          capture_output=True, text=True, cwd=cwd)


def test_the_page_shows_the_script_that_the_test_runs():
    page = (ROOT / "docs" / "own-agent.md").read_text()
    assert SCRIPT.read_text().strip() in page
    code = [line for line in SCRIPT.read_text().splitlines() if line.strip()]
    assert len(code) <= 45


def test_the_run_holds_every_update_in_format_2(own_run):
    meta = json.loads((own_run / "run.json").read_text())
    assert meta["format_version"] == 2 and meta["status"] == "complete"
    assert meta["decision_model"]["kind"] == "mlp"
    assert meta["complete_updates"] == 1 + 2000 // 10  # the initial weights and every update
    run = vol.open_run(own_run)
    assert run.ensemble_size == 1 and run.task == "swingup"
    assert list(run.steps[:3]) == [0, 10, 20]


def test_q_read_back_is_what_the_users_network_computes(own_run):
    run = vol.open_run(own_run)
    w0, b0, w1, b1 = (p[0, 0] for p in run.parameters([run.complete_updates - 1]))
    net = torch.nn.Sequential(torch.nn.Linear(4, 32), torch.nn.Tanh(), torch.nn.Linear(32, 3))
    with torch.no_grad():
        for layer, (w, b) in zip((net[0], net[2]), ((w0, b0), (w1, b1))):
            layer.weight.copy_(w.T)
            layer.bias.copy_(b)
    grid = vol.StateGrid.for_run(run)
    q = vol.q_values(run, grid, updates=[run.complete_updates - 1])  # (update, member, action, ...)
    states = torch.as_tensor(grid.states(), dtype=torch.float32)
    with torch.no_grad():
        expected = net(states.reshape(-1, 4)).numpy()
    got = q.isel(update=0, member=0).transpose(*grid.dims, "action").values.reshape(-1, 3)
    np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-5)


def test_analyze_open_run_and_a_fixed_slice_movie_work_on_it(own_run, tmp_path):
    runs = own_run.parent
    done = volatility_cli("analyze", runs, "--window", "all", "--out", tmp_path / "analysis",
                          "--no-progress", cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    ds = xr.open_dataset(tmp_path / "analysis" / "volatility.nc")
    assert list(ds["run_window_updates"].values) == [1 + 2000 // 10]  # every update
    assert float(ds["change_fraction"].max()) > 0  # an Adam-trained network's decisions move
    ds.close()
    movie = tmp_path / "mine.mp4"
    done = volatility_cli("movie", own_run, "--slice", "fixed", "--window", "all", "--steps", "20",
                          "--out", movie, "--no-progress", cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    assert movie.stat().st_size > 10_000
