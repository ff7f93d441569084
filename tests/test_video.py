"""plots/video.py: frames in hand written as they are."""

from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import pytest  # noqa: E402
from conftest import train_tiny_runs  # noqa: E402
from PIL import Image  # noqa: E402

import volatility as vol  # noqa: E402

GRID = "theta=-pi:pi:20,theta_dot=-10:10:12"


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> Path:
    """Tiny real runs, N_e = 1 and 5, seed 0; every evaluation 'solves' (9 updates)."""
    return train_tiny_runs(tmp_path_factory.mktemp("runs"), sizes=(1, 5), seeds=(0,),
                           total_steps=800, batch_size=64, scg_iterations=3,
                           evaluation_steps=60)


@pytest.fixture(scope="module")
def single(runs):
    return vol.open_run(runs / "swingup-crowdq-e1-s0")


def test_frames_in_hand_are_written_as_they_are(single, tmp_path):
    frames = vol.movie_frames(single, steps=3, window="all", grid=GRID, threads=1)
    path = vol.write_movie(frames, tmp_path / "again.gif", fps=5)
    with Image.open(path) as gif:
        assert gif.n_frames == 3 and gif.size == (frames.shape[2], frames.shape[1])
    assert (path.stat().st_mode & 0o777) == 0o666 & ~_umask()  # not mkstemp's 0o600
    with pytest.raises(ValueError, match="multiples of 16"):
        vol.write_movie(frames[:, :-8], tmp_path / "odd.mp4")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["again.gif"]


def _umask() -> int:
    import os

    mask = os.umask(0o022)
    os.umask(mask)
    return mask
