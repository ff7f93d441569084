"""`volatility features`: Figure 10 written, refusals as one line and nothing written."""

from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import pytest  # noqa: E402
from pixel_helpers import tiny_config

import volatility as vol  # noqa: E402
from agents.core.driver import train_pixels  # noqa: E402
from volatility.cli.main import main  # noqa: E402


@pytest.fixture(scope="module")
def crowd(pixel_runs):
    return vol.open_run(pixel_runs / "swingup-pixels-crowddqn-e3-s0")


@pytest.fixture(scope="module")
def sparse(tmp_path_factory) -> Path:
    """A pixel run that keeps its weights every 3 updates (and at every flush)."""
    root = tmp_path_factory.mktemp("sparse")
    [path] = train_pixels(tiny_config(ensemble_size=1, checkpoint_every=3), [0], root,
                          threads=1, flush_every=100)
    return path


def test_the_features_command_writes_figure_10(crowd, tmp_path, capsys):
    out = tmp_path / "fig10.png"
    assert main(["features", str(crowd.path), "--time", "2", "--update", "-2",
                 "--out", str(out)]) == 0
    assert out.read_bytes().startswith(b"\x89PNG")
    printed = capsys.readouterr().out
    assert printed.startswith(f"wrote {out}: update 7, time step 2")
    assert [p.name for p in tmp_path.iterdir()] == ["fig10.png"]  # no temporary file left


@pytest.mark.parametrize("extra, message", [
    (["--update", "99"], "update 99 is outside 0..8"),
    (["--update", "x"], "--update 'x': give last or an update index"),
    (["--time", "-1"], "--time must lie in 0..2000"),
    (["--features", "1,99", "1,40"], "layer 1 has features 0..19"),
    (["--features", "0,1", "1,40"], "features are numbered from 1"),
    (["--features", "1,20"], "features gives 1 layers but the network has 2"),
    (["--out", "{tmp}/fig10.txt"], "the file must end in .png, .pdf, .svg"),
    (["--out", "{tmp}/a-file/fig10.png"], "a-file exists and is not a folder"),
])
def test_features_refusals_are_one_line_and_write_nothing(crowd, tmp_path, capsys, extra,
                                                          message):
    (tmp_path / "a-file").write_text("not a folder")
    extra = [e.replace("{tmp}", str(tmp_path)) for e in extra]
    out = ["--out", str(tmp_path / "fig10.png")] if "--out" not in extra else []
    assert main(["features", str(crowd.path), *extra, *out]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert message in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a-file"]


def test_features_of_a_run_that_is_not_a_pixel_run_is_one_line(low_dim, tmp_path, capsys):
    assert main(["features", str(low_dim / "swingup-crowdq-e1-s0"), "--out",
                 str(tmp_path / "f.png")]) == 2
    err = capsys.readouterr().err
    assert "is not a pixel run: its decision model is 'mlp'" in err
    assert len(err.strip().splitlines()) == 1 and not list(tmp_path.iterdir())
    with pytest.raises(vol.RunError, match="is not a pixel run"):
        vol.plot_features(low_dim / "swingup-crowdq-e1-s0")


def test_an_update_without_weights_names_the_nearest_kept(sparse, capsys, tmp_path):
    run = vol.open_run(sparse)
    kept = run.weight_updates.tolist()
    missing = next(u for u in range(run.complete_updates) if u not in kept)
    assert main(["features", str(sparse), "--update", str(missing), "--out",
                 str(tmp_path / "f.png")]) == 2
    err = capsys.readouterr().err
    assert f"update {missing} of {run.name} has no weights" in err and "nearest are" in err
    figure = vol.plot_features(run, update="last", time=1)  # the last kept weights
    assert figure.features_info["update"] == kept[-1]
