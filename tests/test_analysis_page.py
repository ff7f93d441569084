"""report/analysis_page.py: the analysis page of tiny real runs."""


import matplotlib

matplotlib.use("Agg")


import volatility as vol  # noqa: E402

GRID = "theta=-3.1416:3.1416:16,theta_dot=-10:10:12"


def test_the_page_takes_extra_figures_before_figure_6(runs, dataset, tmp_path):
    from volatility.report.analysis_page import analysis_report

    report = analysis_report(tmp_path, dataset, vol.open_runs(runs), "volatility analyze x",
                             extra_figures={"fig1.png": "Figure 1"})
    text = report.render()
    assert text.index("Training") < text.index("Figure 6: N_e") and "Figure 1" in text
    assert report.files[:2] == ["volatility.nc", "fig1.png"]
