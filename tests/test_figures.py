"""report/figures.py: the analysis figures of tiny real runs."""


import matplotlib

matplotlib.use("Agg")


from volatility.plots import maps as plots  # noqa: E402
from volatility.report.analysis import FILES, TRAINING_FILES  # noqa: E402
from volatility.report.figures import analysis_figures  # noqa: E402

GRID = "theta=-3.1416:3.1416:16,theta_dot=-10:10:12"


def test_figures_6d_and_7b_share_one_colour_scale(dataset):
    figures = analysis_figures(dataset, 1, 3)
    assert sorted(figures) == sorted(f for f in FILES
                                     if f.endswith(".png") and f not in TRAINING_FILES)
    six_d = figures["fig6d.png"].axes[0].collections[0].get_clim()
    seven_b = figures["fig7b.png"].axes[0].collections[0].get_clim()
    expected = plots.decision_changes_limit(dataset, 1, 3)
    assert six_d == seven_b == (0.0, expected)
    assert expected == max(float(dataset["decision_changes"].max()), 1.0)
