"""report/figures.py: the training figures for the reports, from runs written by hand (evaluation
records only)."""

from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import pytest  # noqa: E402
from conftest import tree  # noqa: E402
from evaluation_runs import write_runs

from volatility.report.figures import write_training_figures  # noqa: E402

# the runs of evaluation_runs.RETURNS


@pytest.fixture
def runs(tmp_path) -> Path:
    return write_runs(tmp_path / "runs")


FILES = ["fig1a", "fig1b", "fig2", "forgetting"]


def test_write_training_figures_for_reports(runs, tmp_path):
    folder = tmp_path / "report"
    folder.mkdir()
    captions = write_training_figures(runs, folder, fmt="svg", choice_seed=1, n=1)
    assert sorted(captions) == sorted([f"{n}.svg" for n in FILES] + ["forgetting.md"])
    assert tree(folder) == sorted(captions)
    assert all(caption and "\n" not in caption for caption in captions.values())
