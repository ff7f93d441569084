"""Figures 1 and 2 and the forgetting table from hand-made evaluation records; `volatility plot`."""

import argparse
import json
import shutil
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from conftest import tree  # noqa: E402

from volatility.cli.plot import add_parser, run_plot  # noqa: E402
from volatility.data.records import RunError  # noqa: E402
from volatility.errors import UsageError  # noqa: E402
from volatility.plots import training as tp  # noqa: E402
from volatility.report.figures import write_training_figures  # noqa: E402
from volatility.stats import curves as tc  # noqa: E402

EVERY = 10_000
THRESHOLD = 1800.0


def write_run(root: Path, ensemble_size: int, seed: int, returns: list[float],
              every: int = EVERY, threshold: float = THRESHOLD, first: int | None = None,
              status: str = "complete") -> Path:
    """A minimal run in the documented format (run.json + evaluation.jsonl, no checkpoints)."""
    run = root / f"foreign-e{ensemble_size}-s{seed}"
    run.mkdir(parents=True)
    start = every if first is None else first
    lines = "".join(json.dumps({"episode": i + 1, "step": start + every * i, "update": 5 * (i + 1),
                                "return": r}) + "\n" for i, r in enumerate(returns))
    (run / "evaluation.jsonl").write_text(lines)
    meta = {"format": "crowd-volatility-run", "format_version": 1, "algorithm": "other",
            "task": "swingup", "seed": seed, "ensemble_size": ensemble_size, "status": status,
            "complete_updates": 1,
            "counts": {"evaluations": len(returns), "evaluation_bytes": len(lines.encode())},
            "config": {"solved_threshold": threshold}, "network": {}}
    (run / "run.json").write_text(json.dumps(meta))
    return run


# N_e = 1: seed 0 solves at 2e4 and forgets twice (800, 100 < 900); seed 1 solves at 4e4 and
# never forgets; seed 2 never solves. N_e = 3: seed 0 solves at 1e4; seed 1 has one evaluation
# fewer (ends at 4e4) and solves at 3e4, then forgets once (-500).
RETURNS = {
    (1, 0): [0, 1900, 800, 1850, 100],
    (1, 1): [100, 200, 300, 1800, 1900],
    (1, 2): [-100, 0, 500, 1000, 1700],
    (3, 0): [1800, 1800, 1900, 1900, 1900],
    (3, 1): [0, 1000, 1800, -500],
}


@pytest.fixture
def runs(tmp_path) -> Path:
    root = tmp_path / "runs"
    for (size, seed), returns in RETURNS.items():
        write_run(root, size, seed, returns)
    return root


# --- data ---------------------------------------------------------------------------------------


def test_evaluation_curves_put_every_run_on_the_union_of_steps(runs):
    curves = tc.evaluation_curves(runs)
    assert curves["return"].dims == ("run", "step")
    assert curves["step"].values.tolist() == [10_000, 20_000, 30_000, 40_000, 50_000]
    assert curves["ensemble_size"].values.tolist() == [1, 1, 1, 3, 3]
    assert curves["seed"].values.tolist() == [0, 1, 2, 0, 1]
    assert curves["run"].values[0] == "foreign-e1-s0"
    short = curves["return"].sel(run="foreign-e3-s1").values
    assert short[:4].tolist() == [0, 1000, 1800, -500] and np.isnan(short[4])
    assert curves["first_solve_step"].values.tolist() == [20_000, 40_000, -1, 10_000, 30_000]
    assert curves["forgetting_events"].values.tolist() == [2, 0, 0, 0, 1]
    assert curves["post_solve_evaluations"].values.tolist() == [3, 1, 0, 4, 1]
    assert curves.attrs["solved_threshold"] == THRESHOLD
    assert (curves["solved_threshold"].values == THRESHOLD).all()
    assert curves["lowest_post_solve_return"].values[0] == 100
    assert np.isnan(curves["lowest_post_solve_return"].values[2])
    assert tc.evaluation_curves(curves) is curves  # read once, plot many times


def test_run_objects_and_collections_read_the_same(runs):
    from volatility.data.records import evaluation_dataset, find_runs

    class FakeRun:  # a Run without checkpoints: only evaluations are needed
        def __init__(self, path):
            self.path, self.name, self.status = path, path.name, "complete"
            self.evaluations = evaluation_dataset(path)

    from_objects = tc.evaluation_curves([FakeRun(p) for p in find_runs(runs)])
    from_path = tc.evaluation_curves(runs)
    np.testing.assert_array_equal(from_objects["return"].values, from_path["return"].values)
    assert from_objects["run"].values.tolist() == from_path["run"].values.tolist()


def test_mean_curve_is_the_hand_computed_mean(runs):
    stats = tc.learning_curves(runs, n_boot=200, seed=1)
    single = stats["mean"].sel(ensemble_size=1).values
    expected = np.mean([RETURNS[(1, s)] for s in range(3)], axis=0)
    np.testing.assert_allclose(single, expected)
    crowd = stats["mean"].sel(ensemble_size=3).values
    np.testing.assert_allclose(crowd, [900, 1400, 1850, 700, 1900])  # the last: one run only
    assert stats["runs_at_step"].sel(ensemble_size=3).values.tolist() == [2, 2, 2, 2, 1]
    assert stats["runs"].values.tolist() == [3, 2]
    low, mean, high = stats["low"].values, stats["mean"].values, stats["high"].values
    assert (low <= mean + 1e-9).all() and (mean <= high + 1e-9).all()
    assert (high - low)[0].max() > 0
    # one run at the last N_e = 3 step: no spread there
    assert low[1, -1] == high[1, -1] == 1900


def test_band_is_seeded_and_zero_width_for_identical_runs(tmp_path):
    for seed in range(4):
        write_run(tmp_path, 5, seed, [0, 1000, 1900, 1300])
    stats = tc.learning_curves(tmp_path, n_boot=50)
    np.testing.assert_array_equal(stats["low"].values, stats["mean"].values)
    np.testing.assert_array_equal(stats["high"].values, stats["mean"].values)
    np.testing.assert_array_equal(stats["mean"].values[0], [0, 1000, 1900, 1300])


def test_bootstrap_is_reproducible_and_its_width_follows_ci(runs):
    a = tc.learning_curves(runs, seed=3)
    b = tc.learning_curves(runs, seed=3)
    np.testing.assert_array_equal(a["low"].values, b["low"].values)
    narrow = tc.learning_curves(runs, ci=0.5, seed=3)
    assert ((narrow["high"] - narrow["low"]) <= (a["high"] - a["low"]) + 1e-9).all()
    with pytest.raises(ValueError, match="ci"):
        tc.learning_curves(runs, ci=95)


def test_smoothing_is_a_trailing_rolling_mean(runs):
    stats = tc.learning_curves(runs, smooth=2, n_boot=10)
    run = np.array(RETURNS[(1, 0)], dtype=float)
    smoothed = [run[0], *((run[1:] + run[:-1]) / 2)]
    others = [np.array(RETURNS[(1, s)], dtype=float) for s in (1, 2)]
    expected = np.mean([smoothed] + [[o[0], *((o[1:] + o[:-1]) / 2)] for o in others], axis=0)
    np.testing.assert_allclose(stats["mean"].sel(ensemble_size=1).values, expected)


def test_solved_fraction_is_the_step_function_of_first_solves(runs):
    fraction = tc.solved_fraction(runs)
    np.testing.assert_allclose(fraction.sel(ensemble_size=1).values,
                               [0, 1 / 3, 1 / 3, 2 / 3, 2 / 3])
    np.testing.assert_allclose(fraction.sel(ensemble_size=3).values, [0.5, 0.5, 1, 1, 1])


def test_choose_runs_is_deterministic_seed_dependent_and_sorted(tmp_path):
    for seed in range(10):
        write_run(tmp_path, 1, seed, [0, 1900])
    first = tc.choose_runs(tmp_path, 1, n=4, seed=2019)
    assert first == tc.choose_runs(tmp_path, 1, n=4, seed=2019)
    seeds = [int(name.rsplit("-s", 1)[1]) for name in first]
    picked = sorted(np.random.default_rng(2019).choice(10, 4, replace=False).tolist())
    assert seeds == picked == sorted(seeds)
    draws = {tuple(tc.choose_runs(tmp_path, 1, n=4, seed=s)) for s in range(6)}
    assert len(draws) > 1
    assert len(tc.choose_runs(tmp_path, 1, n=20)) == 10  # fewer exist: all of them
    with pytest.raises(ValueError, match="ensemble size 7"):
        tc.choose_runs(tmp_path, 7)


def test_forgetting_numbers_match_hand_counts(runs):
    summary = tc.forgetting_summary(runs)
    assert summary["ensemble_size"].values.tolist() == [1, 3]
    assert summary["runs"].values.tolist() == [3, 2]
    assert summary["runs_solved"].values.tolist() == [2, 2]
    assert summary["median_first_solve_step"].values.tolist() == [30_000, 20_000]
    assert summary["runs_forgot"].values.tolist() == [1, 1]
    assert summary["forgetting_evaluations"].values.tolist() == [2, 1]
    assert summary["post_solve_evaluations"].values.tolist() == [4, 5]
    np.testing.assert_allclose(summary["forgetting_fraction"].values, [2 / 4, 1 / 5])
    assert summary["lowest_post_solve_return"].values.tolist() == [100, -500]
    table = tc.format_forgetting(summary)
    assert table.splitlines()[2] == "| 1 | 3 | 2/3 | 30000 | 1/3 | 2 | 4 | 50.0% | 100 |"
    assert table.splitlines()[3] == "| 3 | 2 | 2/2 | 20000 | 1/2 | 1 | 5 | 20.0% | -500 |"


def test_a_size_that_never_solved_reads_as_dashes(tmp_path):
    write_run(tmp_path, 2, 0, [0, 10, 20])
    summary = tc.forgetting_summary(tmp_path)
    assert np.isnan(summary["forgetting_fraction"].values[0])
    row = tc.format_forgetting(summary).splitlines()[2]
    assert row == "| 2 | 1 | 0/1 | - | 0/1 | 0 | 0 | - | - |"
    ax = tp.plot_forgetting(summary)
    assert any("never solved" in t.get_text() for t in ax.texts)


# --- plots --------------------------------------------------------------------------------------


@pytest.mark.parametrize("plot", [tp.plot_learning_curves, tp.plot_solved_fraction, tp.plot_runs,
                                  tp.plot_forgetting])
def test_every_plot_returns_labelled_axes(runs, plot):
    ax = plot(runs)
    assert ax.get_xlabel() and ax.get_ylabel()
    assert ax.lines or ax.patches


def test_plots_draw_into_a_given_axes_with_one_colour_per_size(runs):
    fig, (left, right) = plt.subplots(1, 2)
    assert tp.plot_learning_curves(runs, ax=left) is left
    tp.plot_solved_fraction(runs, ax=right)
    colors = tp.size_colors([1, 3])
    by_label = {line.get_label(): line.get_color() for line in left.lines}
    assert by_label["N_e = 1 (3 runs)"] == colors[1]
    assert {line.get_label(): line.get_color() for line in right.lines}["N_e = 3 (2 runs)"] \
        == colors[3]
    assert right.get_ylim() == (0, 1.02)
    labels = [t.get_text() for t in left.get_legend().get_texts()]
    assert "N_e = 1 (3 runs)" in labels and "N_e = 3 (2 runs)" in labels


def test_plot_runs_shows_the_chosen_runs(runs):
    ax = tp.plot_runs(runs, ensemble_size=1, n=2, seed=0)
    names = tc.choose_runs(runs, 1, n=2, seed=0)
    assert ax.chosen_runs == names
    assert [f"seed {s}" for s in ax.chosen_seeds] == [line.get_label() for line in ax.lines[:2]]
    assert "N_e = 1" in ax.get_title() and "default_rng(0)" in ax.get_title()
    assert tp.plot_runs(runs).chosen_runs == tc.choose_runs(runs, 1)  # default: N_e = 1
    with pytest.raises(ValueError, match="ensemble size 50"):
        tp.plot_runs(runs, ensemble_size=50)


def test_runs_without_checkpoints_or_evaluations(tmp_path):
    with pytest.raises(RunError, match="no runs below"):
        tc.evaluation_curves(tmp_path)
    write_run(tmp_path, 1, 0, [])
    with pytest.raises(RunError, match="evaluation record"):
        tc.evaluation_curves(tmp_path)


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


def test_write_training_figures_for_reports(runs, tmp_path):
    folder = tmp_path / "report"
    folder.mkdir()
    captions = write_training_figures(runs, folder, fmt="svg", choice_seed=1, n=1)
    assert sorted(captions) == sorted([f"{n}.svg" for n in FILES] + ["forgetting.md"])
    assert tree(folder) == sorted(captions)
    assert all(caption and "\n" not in caption for caption in captions.values())


def test_runs_with_deleted_checkpoints_still_plot(tmp_path):
    """Real runs have stores; deleting them must not matter (only evaluations are read)."""
    real = Path(__file__).resolve().parents[1] / "runs" / "repro" / "swingup-crowdq-e1-s0"
    if not real.is_dir():
        pytest.skip("no real runs in this checkout")
    copy = tmp_path / "runs" / real.name
    copy.mkdir(parents=True)
    for name in ("run.json", "evaluation.jsonl"):
        shutil.copy(real / name, copy / name)
    curves = tc.evaluation_curves(tmp_path / "runs")
    assert curves.sizes["run"] == 1 and curves.sizes["step"] > 0
    tp.plot_learning_curves(curves)
