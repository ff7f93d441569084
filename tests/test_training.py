"""plots/training.py: the learning-curve, solved-fraction, runs and forgetting plots."""

import shutil
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import pytest  # noqa: E402
from evaluation_runs import write_runs

from volatility.plots import training as tp  # noqa: E402
from volatility.stats import curves as tc  # noqa: E402

# the runs of evaluation_runs.RETURNS


@pytest.fixture
def runs(tmp_path) -> Path:
    return write_runs(tmp_path / "runs")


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
