"""plots/canvases/swingup.py, the swing-up canvas of the movies: a pixel run's two input frames
enlarged at every step, none for a low-dimensional run."""


import matplotlib

matplotlib.use("Agg")

import numpy as np  # noqa: E402
import pytest  # noqa: E402

import volatility as vol  # noqa: E402
from volatility.plots.canvases import swingup as movie_module  # noqa: E402
from volatility.plots.features import enlarge, seen_frames  # noqa: E402

SMALL_GRID = "theta=-pi:pi:8,theta_dot=-10:10:6"


@pytest.fixture(scope="module")
def crowd(pixel_runs):
    return vol.open_run(pixel_runs / "swingup-pixels-crowddqn-e3-s0")


def positions(image: np.ndarray, block: np.ndarray) -> list[list[int]]:
    """Where ``block`` (grey) occurs exactly in the RGB ``image``, as (row, column)."""
    grey = (image[..., 0] == image[..., 1]) & (image[..., 1] == image[..., 2])
    levels = np.where(grey, image[..., 0].astype(int), -1)
    h, w = block.shape
    block = block.astype(int)
    rows, columns = np.indices((levels.shape[0] - h + 1, levels.shape[1] - w + 1))
    ok = np.ones(rows.shape, dtype=bool)
    for y, x in np.random.default_rng(0).integers(0, (h, w), size=(40, 2)):  # a cheap sieve
        ok &= levels[y:y + rows.shape[0], x:x + rows.shape[1]] == block[y, x]
    return [[int(r), int(c)] for r, c in zip(rows[ok], columns[ok])
            if np.array_equal(levels[r:r + h, c:c + w], block)]


def test_a_pixel_movie_shows_the_two_input_frames_enlarged_at_every_step(crowd):
    frames = vol.movie_frames(crowd, steps=3, window="all", slice="fixed", grid=SMALL_GRID,
                              threads=1)
    assert frames.shape[0] == 3 and frames.shape[1] % 16 == 0 and frames.shape[2] % 16 == 0
    assert frames.shape[1] > 640  # a row of input frames beneath the low-dimensional layout
    path = vol.trajectory(crowd, "last", 2)
    states = np.stack([path[v].values for v in crowd.state_variables], axis=-1)
    seen = seen_frames(movie_module.task_of(crowd), states)
    scale = 3  # 64 x 24 frames, two side by side in a 477-pixel panel
    spots = set()
    for t in range(3):
        for c in range(2):
            found = positions(frames[t], enlarge(seen[t, c], scale))
            assert found, f"frame {c} of time {t} is not in the movie"
            spots.add((c, *found[-1 if c else 0]))
    assert len({(c, y, x) for c, y, x in spots}) == 2  # the same two places at every step
    assert not np.array_equal(seen[1, 0], seen[1, 1])  # (a moving pole: the pair differs)


def test_a_low_dimensional_movie_draws_no_input_frames(low_dim, monkeypatch):
    def refuse(*_):
        raise AssertionError("a low-dimensional run has no input frames")

    monkeypatch.setattr(movie_module, "seen_frames", refuse)
    run = vol.open_run(low_dim / "swingup-crowdq-e1-s0")
    frames = vol.movie_frames(run, steps=2, window="all", slice="fixed", grid=SMALL_GRID,
                              threads=1)
    assert frames.shape == (2, 640, 672, 3)  # the layout of before
