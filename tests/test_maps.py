"""plots/maps.py: every map of an analysis of tiny real runs, labelled, on shared scales."""


import matplotlib

matplotlib.use("Agg")

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from volatility.plots import maps as plots  # noqa: E402

GRID = "theta=-3.1416:3.1416:16,theta_dot=-10:10:12"


# --- the plot functions -----------------------------------------------------------------------


def labelled(ax) -> bool:
    return bool(ax.get_xlabel()) and bool(ax.get_ylabel()) and bool(ax.get_title())


@pytest.mark.parametrize("plot, kwargs", [
    (plots.plot_q_surface, {}),
    (plots.plot_q_difference, {}),
    (plots.plot_decision_changes, {}),
    (plots.plot_decision_changes, {"ensemble_size": 3, "vmax": 4.0}),
    (plots.plot_majority_size, {}),
    (plots.plot_majority_size, {"fraction": True}),
    (plots.plot_churn, {"log": True, "smooth": 2}),
    (plots.plot_churn, {"log": "auto"}),
])
def test_every_plot_returns_labelled_axes(dataset, plot, kwargs):
    ax = plot(dataset, **kwargs)
    assert labelled(ax)
    if plot is not plots.plot_churn:
        assert ax.get_xlabel() == "theta (rad)" and ax.get_ylabel() == "theta_dot (rad/s)"
        assert "N_e = " in ax.get_title() and "window all" in ax.get_title()
        colorbar = ax.collections[0].colorbar
        assert colorbar is not None and colorbar.ax.get_ylabel()


def test_q_per_action_is_one_panel_per_action_on_one_scale(dataset):
    axes = plots.plot_q_per_action(dataset)
    assert isinstance(axes, np.ndarray) and axes.size == 3
    assert [ax.get_title() for ax in axes] == ["a = -1", "a = 0", "a = +1"]
    assert all(labelled(ax) for ax in axes)
    assert len({ax.collections[0].get_clim() for ax in axes}) == 1


def test_q_difference_is_centred_at_zero_and_sizes_default_sensibly(dataset):
    low, high = plots.plot_q_difference(dataset).collections[0].get_clim()
    assert low == -high
    assert "N_e = 1" in plots.plot_q_surface(dataset).get_title()
    assert "N_e = 3" in plots.plot_majority_size(dataset).get_title()
    assert plots.plot_majority_size(dataset).collections[0].get_clim() == (0.0, 3.0)
    with pytest.raises(ValueError, match="no ensemble size 7"):
        plots.plot_q_surface(dataset, 7)


def test_titles_carry_the_papers_numbers_only_when_numbered(dataset):
    numbered = plots.plot_q_surface(dataset).get_title()
    plain = plots.plot_q_surface(dataset, numbered=False).get_title()
    assert numbered.startswith("Fig. 6a: Q surface") and plain.startswith("Q surface")
    assert plain == numbered.removeprefix("Fig. 6a: ")
    assert plots.plot_majority_size(dataset, numbered=False).get_title().startswith(
        "Majority size\nN_e = 3")
    title = plots.plot_decision_changes(dataset, numbered=False).get_title()
    assert title.startswith("Decision changes per cell") and "Fig" not in title
    axes = plots.plot_q_per_action(dataset, numbered=False)
    assert axes[0].figure._suptitle.get_text().startswith("Q(s, a) per action")
    # the actions are named by the analysis's own values, whatever they are
    other = dataset.assign_coords(action=[0.0, 1.0, 2.0])
    assert plots.q_difference_name(other) == "Q(a=0) - Q(a=+2)"
    assert "Q(a=0) - Q(a=+2)" in plots.plot_q_difference(other, numbered=False).get_title()
    assert [ax.get_title() for ax in plots.plot_q_per_action(other)] == ["a = 0", "a = +1",
                                                                        "a = +2"]
