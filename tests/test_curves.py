"""stats/curves.py: learning curves, bands, solved fractions, chosen runs and forgetting, on runs
written by hand."""

from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import numpy as np  # noqa: E402
import pytest  # noqa: E402
from evaluation_runs import RETURNS, THRESHOLD, write_run, write_runs

from volatility.data.records import RunError  # noqa: E402
from volatility.plots import training as tp  # noqa: E402
from volatility.stats import curves as tc  # noqa: E402

# the runs of evaluation_runs.RETURNS


@pytest.fixture
def runs(tmp_path) -> Path:
    return write_runs(tmp_path / "runs")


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


def test_runs_without_checkpoints_or_evaluations(tmp_path):
    with pytest.raises(RunError, match="no runs below"):
        tc.evaluation_curves(tmp_path)
    write_run(tmp_path, 1, 0, [])
    with pytest.raises(RunError, match="evaluation record"):
        tc.evaluation_curves(tmp_path)
