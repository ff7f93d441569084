"""`volatility movie`: the file and what it drew, the default folder, bad options as one-line
errors."""


import matplotlib

matplotlib.use("Agg")


import matplotlib
import pytest  # noqa: E402

import volatility as vol
from volatility.cli.main import main  # noqa: E402

GRID = "theta=-pi:pi:20,theta_dot=-10:10:12"


def test_the_cli_writes_a_movie_and_prints_what_it_drew(movie_runs, tmp_path, capsys):
    out = tmp_path / "cmp.mp4"
    code = main(["movie", str(movie_runs / "swingup-crowdq-e1-s0"), "--compare",
                 str(movie_runs / "swingup-crowdq-e5-s0"), "--steps", "5", "--window", "all",
                 "--grid", GRID, "--threads", "1", "--no-progress", "--out", str(out)])
    assert code == 0 and out.is_file()
    printed = capsys.readouterr().out
    assert "5 frames" in printed and "colour scale" in printed


def test_the_default_output_lands_in_the_analysis_folder(movie_runs, capsys):
    code = main(["movie", str(movie_runs / "swingup-crowdq-e5-s0"), "--steps", "2", "--window",
                 "all", "--grid", GRID, "--threads", "1", "--no-progress", "--format", "gif"])
    assert code == 0
    assert (movie_runs / "analysis" / "movie-swingup-crowdq-e5-s0.gif").is_file()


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
def test_bad_options_give_one_line_errors_and_write_nothing(movie_runs, tmp_path, capsys, extra,
                                                            message):
    before = sorted(p.name for p in tmp_path.iterdir())
    args = ["movie", str(movie_runs / "swingup-crowdq-e1-s0"), "--no-progress", "--threads", "1"]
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


# --- a pixel run's movie ----------------------------------------------------------------------


SMALL_GRID = "theta=-pi:pi:8,theta_dot=-10:10:6"


@pytest.fixture(scope="module")
def crowd(pixel_runs):
    return vol.open_run(pixel_runs / "swingup-pixels-crowddqn-e3-s0")


def test_the_movie_command_writes_a_pixel_movie(crowd, tmp_path, capsys):
    import imageio.v2 as imageio

    out = tmp_path / "m.mp4"
    assert main(["movie", str(crowd.path), "--steps", "2", "--window", "all", "--slice",
                 "fixed", "--grid", SMALL_GRID, "--out", str(out), "--no-progress"]) == 0
    assert "wrote" in capsys.readouterr().out
    frame = imageio.get_reader(out, format="FFMPEG").get_data(1)
    assert frame.shape[0] % 16 == 0 and frame.shape[1] % 16 == 0 and frame.shape[0] > 640
