"""plots/movies.py: movies (Figures 8, 9) of tiny real swing-up runs: their frames, shared colour
scales, fixed slices, decisions, interrupted writes."""


import matplotlib

matplotlib.use("Agg")

import imageio.v2 as imageio  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from conftest import exact_change_fraction  # noqa: E402
from PIL import Image  # noqa: E402

import volatility as vol  # noqa: E402
from volatility.plots import video as video_module  # noqa: E402
from volatility.plots.canvases import swingup  # noqa: E402

GRID = "theta=-pi:pi:20,theta_dot=-10:10:12"


def test_an_mp4_movie_has_the_frames_asked_for_and_sizes_divisible_by_16(single, tmp_path):
    info = {}
    path = vol.movie(single, tmp_path / "m.mp4", steps=17, window="all", grid=GRID,
                     threads=1, info=info)
    reader = imageio.get_reader(str(path), format="FFMPEG")
    try:
        assert reader.count_frames() == 17
        width, height = reader.get_meta_data()["size"]
        first = reader.get_data(0)
    finally:
        reader.close()
    assert width % 16 == 0 and height % 16 == 0
    assert first.shape == (height, width, 3)
    assert info["frames"] == 17
    assert list(tmp_path.iterdir()) == [path]  # no temporary file left behind


def test_a_compared_pair_shares_one_colour_scale(single, crowd, tmp_path):
    info = {}
    path = vol.movie(single, tmp_path / "pair.gif", compare=crowd, steps=6, window="all",
                     grid=GRID, threads=1, width=800, info=info)
    with Image.open(path) as gif:
        assert gif.n_frames == 6
        assert gif.size[0] == 800 and gif.size[0] % 16 == 0 and gif.size[1] % 16 == 0
    tops = info["max_change_fraction"]
    assert info["vmax"] == pytest.approx(max(tops))
    frames = vol.movie_frames(single, crowd, steps=3, window="all", grid=GRID, threads=1,
                              vmax=0.5)
    assert frames.shape[0] == 3 and frames.dtype == np.uint8
    # Both panels are drawn with the same normalisation: the canvas keeps one norm per image.
    stream, count, details = swingup.frames(
        [single, crowd], steps=2, update="last", window="all", slice="follow", grid=GRID,
        vmax=None, decisions=False, every=1, width=None, threads=1, progress=False)
    assert count == 2 and details["vmax"] == pytest.approx(max(details["max_change_fraction"]))


def test_a_fixed_slice_movie_uses_one_map_for_every_frame(crowd):
    maps = vol.slice_change_fraction(crowd, np.zeros((1, 4)), GRID, "all", threads=1)
    np.testing.assert_array_equal(maps.values[0], exact_change_fraction(crowd, np.zeros(4)))
    frames = vol.movie_frames(crowd, steps=4, window="all", slice="fixed",
                              grid=vol.StateGrid.parse(GRID), threads=1)
    assert frames.shape[0] == 4


def test_a_decisions_movie_has_one_frame_per_chosen_update(crowd, tmp_path):
    frames = vol.movie_frames(crowd, decisions=True, every=3, grid=GRID, threads=1)
    assert frames.shape[0] == len(range(0, crowd.complete_updates, 3))
    assert frames.shape[1] % 16 == 0 and frames.shape[2] % 16 == 0
    assert not np.array_equal(frames[0], frames[-1])


def test_an_interrupted_write_leaves_no_partial_file(single, tmp_path, monkeypatch):
    target = tmp_path / "m.mp4"
    target.write_bytes(b"an older movie")

    def fail(path, frames, fps):
        path.write_bytes(b"half")
        raise KeyboardInterrupt

    monkeypatch.setattr(video_module, "_write_mp4", fail)
    with pytest.raises(KeyboardInterrupt):
        vol.movie(single, target, steps=2, window="all", grid=GRID, threads=1)
    assert target.read_bytes() == b"an older movie"
    assert list(tmp_path.iterdir()) == [target]


def test_a_decisions_movie_draws_no_decision_grey_where_no_member_is_finite(single, tmp_path):
    import shutil

    import zarr

    copy = shutil.copytree(single.path, tmp_path / "nan")
    array = zarr.open_array(copy / "checkpoints.zarr" / "b1", mode="r+")
    values = array[:]
    values[2] = np.nan  # update 2: the only member's Q NaN everywhere
    array[:] = values
    run = vol.open_run(copy)
    grid = vol.StateGrid.parse(GRID)
    movie = swingup._DecisionMovie([run], grid, [np.arange(4)], None, 1, False)
    maps = dict(next(movie._stream[0]) for _ in range(4))
    assert (maps[2] == swingup.NO_DECISION_RGBA).all()  # grey, not the colour of an action
    assert not (maps[1] == swingup.NO_DECISION_RGBA).all(axis=-1).any()
