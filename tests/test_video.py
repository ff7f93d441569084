"""plots/video.py: frames in hand written as they are."""


import matplotlib

matplotlib.use("Agg")

import pytest  # noqa: E402
from PIL import Image  # noqa: E402

import volatility as vol  # noqa: E402

GRID = "theta=-pi:pi:20,theta_dot=-10:10:12"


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
