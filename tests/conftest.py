"""Shared test helpers: tiny real runs (and the fixtures several test modules train them in,
once per module), a file-tree listing, run.json edits, figures closed after each test."""

import json
import shutil
import sys
from pathlib import Path

import pytest
import xarray as xr
from pixel_helpers import tiny_config

import volatility as vol
from agents.algorithms.crowdq import CrowdQConfig
from agents.core.driver import train_pixels, train_swingup

ANALYSIS_GRID = "theta=-3.1416:3.1416:16,theta_dot=-10:10:12"
MOVIE_GRID = "theta=-pi:pi:20,theta_dot=-10:10:12"


def train_tiny_runs(root: Path, sizes=(1, 3), seeds=(0, 1), **config) -> Path:
    """Real runs that train in about a second: 200-step episodes, 2 replays of 32 samples,
    2 SCG iterations, 50-step evaluations, and a threshold so low that every evaluation
    'solves' (so the analysis windows are not empty). ``config`` overrides any setting."""
    settings = dict(total_steps=600, steps_per_episode=200, replays_per_episode=2,
                    batch_size=32, scg_iterations=2, evaluation_steps=50,
                    solved_threshold=-1e9) | config
    for size in sizes:
        train_swingup(CrowdQConfig(ensemble_size=size, **settings), list(seeds), root, threads=1)
    return root


@pytest.fixture(scope="session")
def trained(tmp_path_factory):
    """Two tiny real runs (N_e = 2, seeds 0 and 1) from the training code, about 3 s; read only."""
    root = tmp_path_factory.mktemp("trained")
    config = CrowdQConfig(ensemble_size=2, total_steps=600, steps_per_episode=200,
                          replays_per_episode=2, batch_size=32, scg_iterations=2,
                          evaluation_steps=50)
    train_swingup(config, [0, 1], root, threads=1)
    return root


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> Path:
    """Tiny real runs, N_e = 1 and 3, seeds 0 and 1; every evaluation 'solves' (7 updates)."""
    return train_tiny_runs(tmp_path_factory.mktemp("runs"))


@pytest.fixture(scope="module")
def dataset(runs, tmp_path_factory) -> xr.Dataset:
    """The analysis of ``runs``, as read back from netCDF (what the plots must work with)."""
    grid = vol.StateGrid.parse(ANALYSIS_GRID)
    path = tmp_path_factory.mktemp("nc") / "volatility.nc"
    vol.analyze(runs, grid, window="all", progress=False, threads=1).to_netcdf(path)
    with xr.open_dataset(path) as ds:
        return ds.load()


@pytest.fixture(scope="module")
def pixel_runs(tmp_path_factory) -> Path:
    """Tiny pixel crowd DQN runs (``pixel_helpers.tiny_config``), N_e = 1 and 3, seed 0."""
    root = tmp_path_factory.mktemp("pixels")
    for size in (1, 3):
        train_pixels(tiny_config(ensemble_size=size), [0], root, threads=1)
    return root


@pytest.fixture(scope="module")
def low_dim(tmp_path_factory) -> Path:
    """One tiny low-dimensional swing-up run, N_e = 1, seed 0."""
    return train_tiny_runs(tmp_path_factory.mktemp("low"), sizes=(1,), seeds=(0,))


@pytest.fixture(scope="module")
def movie_runs(tmp_path_factory) -> Path:
    """Tiny real runs for the movies, N_e = 1 and 5, seed 0; every evaluation 'solves'
    (9 updates)."""
    return train_tiny_runs(tmp_path_factory.mktemp("runs"), sizes=(1, 5), seeds=(0,),
                           total_steps=800, batch_size=64, scg_iterations=3,
                           evaluation_steps=60)


@pytest.fixture(scope="module")
def single(movie_runs):
    """The N_e = 1 run of ``movie_runs``."""
    return vol.open_run(movie_runs / "swingup-crowdq-e1-s0")


@pytest.fixture(scope="module")
def crowd(movie_runs):
    """The N_e = 5 run of ``movie_runs`` (a module's own ``crowd`` replaces it)."""
    return vol.open_run(movie_runs / "swingup-crowdq-e5-s0")


def exact_change_fraction(run, state, grid_spec=MOVIE_GRID, window="all"):
    """The analysis path (torch, q_values -> vote -> change_fraction) on the slice at ``state``."""
    fixed = {v: float(x) for v, x in zip(run.state_variables, state)
             if v not in ("theta", "theta_dot")}
    grid = vol.StateGrid.parse(grid_spec, ",".join(f"{k}={v!r}" for k, v in fixed.items()))
    q = vol.q_values(run, grid, updates=vol.select_window(run, window), threads=1)
    return vol.change_fraction(vol.ensemble_decision(q)).values


def copy_runs(runs: Path, dest: Path, pattern: str = "*") -> Path:
    """Copies of the runs in ``runs`` whose names match ``pattern``, into ``dest``."""
    for run in sorted(runs.glob(pattern)):
        if (run / "run.json").is_file():
            shutil.copytree(run, dest / run.name)
    return dest


def edit_meta(run: Path, **changes) -> None:
    """Set fields of ``run``'s run.json (an edit a test makes on purpose)."""
    meta = json.loads((run / "run.json").read_text())
    meta.update(changes)
    (run / "run.json").write_text(json.dumps(meta))


def tree(root: Path) -> list[str]:
    """Every path below ``root``, relative and sorted (to see that nothing extra was left)."""
    return sorted(str(p.relative_to(root)) for p in root.rglob("*"))


@pytest.fixture(autouse=True)
def close_figures():
    """Close pyplot figures a test opened (only if it used pyplot at all)."""
    yield
    if "matplotlib.pyplot" in sys.modules:
        sys.modules["matplotlib.pyplot"].close("all")
