"""Shared test helpers: tiny real runs, a file-tree listing, figures closed after each test."""

import sys
from pathlib import Path

import pytest

from agents.algorithms.crowdq import CrowdQConfig
from agents.core.driver import train_swingup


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


def tree(root: Path) -> list[str]:
    """Every path below ``root``, relative and sorted (to see that nothing extra was left)."""
    return sorted(str(p.relative_to(root)) for p in root.rglob("*"))


@pytest.fixture(autouse=True)
def close_figures():
    """Close pyplot figures a test opened (only if it used pyplot at all)."""
    yield
    if "matplotlib.pyplot" in sys.modules:
        sys.modules["matplotlib.pyplot"].close("all")
