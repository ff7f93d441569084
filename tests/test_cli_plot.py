"""`volatility plot`: every file, the default folder, bad input as one-line usage errors."""

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import pytest  # noqa: E402
from conftest import tree  # noqa: E402
from evaluation_runs import write_runs

from volatility.cli.plot import add_parser, run_plot  # noqa: E402
from volatility.errors import UsageError  # noqa: E402
from volatility.stats import curves as tc  # noqa: E402

# the runs of evaluation_runs.RETURNS


@pytest.fixture
def runs(tmp_path) -> Path:
    return write_runs(tmp_path / "runs")


# --- the command line ---------------------------------------------------------------------------


def plot_args(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="volatility")
    add_parser(parser.add_subparsers(dest="command"))
    return parser.parse_args(["plot", *argv])


FILES = ["fig1a", "fig1b", "fig2", "forgetting"]


@pytest.mark.parametrize("fmt", ["png", "pdf"])
def test_cli_writes_every_file_and_leaves_others(runs, tmp_path, capsys, fmt):
    out = tmp_path / "figures"
    out.mkdir()
    (out / "mine.txt").write_text("keep")
    args = plot_args(str(runs), "--out", str(out), "--format", fmt, "--no-progress",
                     "--runs-per-size", "2", "--choice-seed", "7")
    assert args.handler is run_plot
    assert run_plot(args) == 0
    expected = sorted([f"{name}.{fmt}" for name in FILES] + ["forgetting.md", "mine.txt"])
    assert tree(out) == expected
    magic = b"%PDF" if fmt == "pdf" else b"\x89PNG"
    assert (out / f"fig1a.{fmt}").read_bytes().startswith(magic)
    assert not [p for p in tmp_path.iterdir() if "partial" in p.name]
    printed = capsys.readouterr().out
    seeds = [int(n.rsplit("-s", 1)[1]) for n in tc.choose_runs(runs, 1, n=2, seed=7)]
    assert (f"Figure 2: N_e = 1 seeds {', '.join(map(str, seeds))} (drawn with default_rng(7))"
            in printed)
    assert "Figure 2: N_e = 3 seeds 0, 1" in printed
    assert "| 1 | 3 | 2/3 |" in printed
    assert "| 1 | 3 | 2/3 |" in (out / "forgetting.md").read_text()


def test_cli_default_output_is_runs_analysis(runs, capsys):
    assert run_plot(plot_args(str(runs), "--no-progress")) == 0
    assert tree(runs / "analysis") == sorted([f"{n}.png" for n in FILES] + ["forgetting.md"])
    # and the runs still read (the analysis folder holds no run)
    assert tc.evaluation_curves(runs).sizes["run"] == 5


@pytest.mark.parametrize("problem", ["missing", "empty", "runs-per-size", "not-a-folder"])
def test_cli_bad_input_is_a_one_line_usage_error_and_writes_nothing(tmp_path, runs, problem):
    out = tmp_path / "out"
    target = {"missing": tmp_path / "nowhere", "empty": tmp_path / "empty"}.get(problem, runs)
    if problem == "empty":
        target.mkdir()
    argv = [str(target), "--out", str(out), "--no-progress"]
    if problem == "runs-per-size":
        argv += ["--runs-per-size", "0"]
    if problem == "not-a-folder":
        out.write_text("a file")
    before = tree(tmp_path)
    with pytest.raises(UsageError) as error:
        run_plot(plot_args(*argv))
    message = str(error.value)
    assert message and "\n" not in message
    assert tree(tmp_path) == before
