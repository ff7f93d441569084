"""Movies (Figures 8, 9): the rollout, the change maps over moving slices, the files, the CLI."""

import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import imageio.v2 as imageio  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from conftest import train_tiny_runs  # noqa: E402
from PIL import Image  # noqa: E402

import volatility as vol  # noqa: E402
from volatility.cli.main import main  # noqa: E402
from volatility.data.models.mlp_kernel import tanh_approx  # noqa: E402
from volatility.plots import video as video_module  # noqa: E402
from volatility.plots.canvases import swingup  # noqa: E402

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


@pytest.fixture(scope="module")
def crowd(runs):
    return vol.open_run(runs / "swingup-crowdq-e5-s0")


def exact_change_fraction(run, state, grid_spec=GRID, window="all"):
    """The analysis path (torch, q_values -> vote -> change_fraction) on the slice at ``state``."""
    fixed = {v: float(x) for v, x in zip(run.state_variables, state)
             if v not in ("theta", "theta_dot")}
    grid = vol.StateGrid.parse(grid_spec, ",".join(f"{k}={v!r}" for k, v in fixed.items()))
    q = vol.q_values(run, grid, updates=vol.select_window(run, window), threads=1)
    return vol.change_fraction(vol.ensemble_decision(q)).values


def test_the_kernels_tanh_is_as_accurate_as_float32_allows():
    x = np.linspace(-12, 12, 200_001, dtype=np.float32)
    error = np.abs(tanh_approx(x).astype(np.float64) - np.tanh(x.astype(np.float64)))
    assert error.max() < 5e-7
    far = tanh_approx(np.array([-50.0, 50.0, 1e30], np.float32))  # clipped arguments saturate
    np.testing.assert_allclose(far, [-1.0, 1.0, 1.0], atol=5e-7, rtol=0)


def test_change_maps_over_moving_slices_equal_the_analysis_slice_by_slice(crowd, single):
    for run in (crowd, single):
        path = vol.trajectory(run, steps=40)
        states = np.stack([path[v].values for v in run.state_variables], axis=-1)[::8]
        maps = vol.slice_change_fraction(run, states, GRID, "all", threads=1)
        assert maps.dims == ("frame", "theta_dot", "theta")
        assert maps.shape == (len(states), 12, 20)
        assert maps.attrs["window_updates"] == run.complete_updates
        for k, state in enumerate(states):
            np.testing.assert_array_equal(maps.values[k], exact_change_fraction(run, state))
        # The slices really move with the agent: the cart's x and x_dot change the maps.
        assert len({maps.values[k].tobytes() for k in range(len(states))}) > 1


def test_the_general_network_path_gives_the_same_maps(crowd):
    states = np.array([[0.3, -0.5, 2.0, 1.0], [-1.0, 1.0, 0.0, 0.0]])
    fast = vol.slice_change_fraction(crowd, states, GRID, "all", threads=1)
    general = vol.slice_change_fraction(crowd, states, GRID, "all", threads=1, fast=False)
    np.testing.assert_array_equal(fast.values, general.values)


def test_the_rollout_is_the_agent_that_training_evaluated(crowd):
    records = [json.loads(line) for line in
               (crowd.path / "evaluation.jsonl").read_text().splitlines()]
    last = records[-1]
    path = vol.trajectory(crowd, update=last["update"], steps=crowd.config["evaluation_steps"])
    assert path.attrs["return"] == last["return"]
    assert path.sizes["time"] == crowd.config["evaluation_steps"] + 1
    np.testing.assert_array_equal(path["theta"].values[0], np.pi)  # the start state: hanging
    assert np.nansum(path["reward"].values) == last["return"]
    assert set(np.unique(path["action"].values[:-1])) <= {-1.0, 0.0, 1.0}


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


def test_the_cli_writes_a_movie_and_prints_what_it_drew(runs, tmp_path, capsys):
    out = tmp_path / "cmp.mp4"
    code = main(["movie", str(runs / "swingup-crowdq-e1-s0"), "--compare",
                 str(runs / "swingup-crowdq-e5-s0"), "--steps", "5", "--window", "all",
                 "--grid", GRID, "--threads", "1", "--no-progress", "--out", str(out)])
    assert code == 0 and out.is_file()
    printed = capsys.readouterr().out
    assert "5 frames" in printed and "colour scale" in printed


def test_the_default_output_lands_in_the_analysis_folder(runs, capsys):
    code = main(["movie", str(runs / "swingup-crowdq-e5-s0"), "--steps", "2", "--window",
                 "all", "--grid", GRID, "--threads", "1", "--no-progress", "--format", "gif"])
    assert code == 0
    assert (runs / "analysis" / "movie-swingup-crowdq-e5-s0.gif").is_file()


@pytest.mark.parametrize("extra, message", [
    (["--steps", "0"], "--steps must be at least 1"),
    (["--fixed", "x=1"], "--fixed sets the slice"),
    (["--update", "soon"], "--update 'soon'"),
    (["--update", "999"], "outside 0..8"),
    (["--window", "5:1"], "--window"),
    (["--grid", "theta=0:1"], "--grid/--fixed"),
    (["--out", "movie.avi"], "must end in .mp4 or .gif"),
    (["--window", "solved"], "window 'solved' is empty"),
])
def test_bad_options_give_one_line_errors_and_write_nothing(runs, tmp_path, capsys, extra,
                                                            message):
    before = sorted(p.name for p in tmp_path.iterdir())
    args = ["movie", str(runs / "swingup-crowdq-e1-s0"), "--no-progress", "--threads", "1"]
    if "--out" not in extra:
        args += ["--out", str(tmp_path / "m.mp4")]
    code = main(args + extra)
    err = capsys.readouterr().err
    assert code == 2
    assert message in err and len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert sorted(p.name for p in tmp_path.iterdir()) == before


def test_a_missing_run_directory_is_named(tmp_path, capsys):
    code = main(["movie", str(tmp_path / "nothing"), "--no-progress"])
    err = capsys.readouterr().err
    assert code == 2 and "does not exist" in err and len(err.strip().splitlines()) == 1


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


def test_frames_in_hand_are_written_as_they_are(single, tmp_path):
    frames = vol.movie_frames(single, steps=3, window="all", grid=GRID, threads=1)
    path = vol.write_movie(frames, tmp_path / "again.gif", fps=5)
    with Image.open(path) as gif:
        assert gif.n_frames == 3 and gif.size == (frames.shape[2], frames.shape[1])
    assert (path.stat().st_mode & 0o777) == 0o666 & ~_umask()  # not mkstemp's 0o600
    with pytest.raises(ValueError, match="multiples of 16"):
        vol.write_movie(frames[:, :-8], tmp_path / "odd.mp4")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["again.gif"]


def test_the_solved_window_of_a_short_run_opens_with_a_lower_min_step(single):
    with pytest.raises(vol.EmptyWindowError):
        vol.slice_change_fraction(single, np.zeros((1, 4)), GRID, "solved")
    maps = vol.slice_change_fraction(single, np.zeros((1, 4)), GRID, "solved", min_step=0)
    assert maps.attrs["window_updates"] == len(vol.select_window(single, "solved", 0))


def _umask() -> int:
    import os

    mask = os.umask(0o022)
    os.umask(mask)
    return mask
