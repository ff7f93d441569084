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


def test_captions_name_the_runs_actions_and_the_papers_figures_only_when_numbered(dataset):
    import re

    from volatility.report.analysis_page import CAPTIONS, PAGES, figure_caption

    # the swing-up's analysis: the captions as they are
    assert all(figure_caption(name, dataset) == text for name, text in CAPTIONS.items())
    other = dataset.assign_coords(action=[0.0, 1.0, 2.0])  # e.g. Acrobot's three actions
    assert figure_caption("fig6c.png", other).startswith("Figure 6c. Q(a=0) - Q(a=+2)")
    for name in CAPTIONS:
        text = figure_caption(name, other, numbered=False)
        assert not re.search(r"\bFig(ure)?s?\.? ?\d", text), (name, text)
        assert text == text.strip() and text[:1].isalnum()
    assert figure_caption("fig6c.png", other, numbered=False).startswith("Q(a=0) - Q(a=+2)")
    figures = PAGES["discrete"].draw(dataset, 1, 3, numbered=False)
    titles = [ax.get_title() for f in figures.values() for ax in f.axes]
    assert titles and not [t for t in titles if re.search(r"\bFig\. ?\d", t)]


def test_the_page_names_the_papers_figures_only_for_its_tasks(runs, dataset, tmp_path):
    import re

    from volatility.report.analysis_page import analysis_report

    collection = vol.open_runs(runs)
    paper = analysis_report(tmp_path, dataset, collection, "volatility analyze x").render()
    assert "(Figures 6d and 7b over the window" in paper and "Figure 6: N_e = 1" in paper
    mine = analysis_report(tmp_path, dataset, collection, "volatility analyze x",
                           numbered=False).render()
    assert not re.search(r"\bFig(ure)?s?\.? ?\d", mine)
    assert not re.search(r"\{\w+\}", paper) and not re.search(r"\{\w+\}", mine)
    assert "(the decision-change maps over the window" in mine
    assert "Q and decisions: N_e = 1" in mine
