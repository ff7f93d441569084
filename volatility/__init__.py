"""Decision-space volatility of crowd ensembles of Q-functions.

Reads runs in the documented run format (``docs/run-format.md``), evaluates argmax_a Q over grids
of states for every checkpoint and measures how the decision space moves. The command-line tool
``volatility`` is a thin layer over this package's public functions::

    import volatility as vol

    runs = vol.open_runs("runs/repro")
    run = runs.groups["swingup-crowdq-e20"][0]
    q = vol.q_values(run, vol.StateGrid(), updates=slice(-50, None))
    changes = vol.decision_changes(vol.ensemble_decision(q))
    ds = vol.analyze(runs, window="solved")  # per ensemble size; ds.to_netcdf("volatility.nc")
    vol.plot_decision_changes(ds, 20)         # Figure 7b; vol.plot_learning_curves(runs): 1a
    vol.movie(run, "movie.mp4")               # Figure 9: the agent's path, frame by frame

``docs/analysis.md`` defines the dimensions, windows and metrics.
"""

from importlib import import_module
from importlib.metadata import PackageNotFoundError, version
from typing import Any

try:
    __version__ = version("crowd-volatility")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0.1.0"

# The public API, re-exported flat but imported on first use (PEP 562): the command line
# imports this package for __version__ and should not pay for torch and xarray to print --help.
_EXPORTS = {
    "open_run": "volatility.data.runs",
    "open_runs": "volatility.data.runs",
    "Run": "volatility.data.runs",
    "RunCollection": "volatility.data.runs",
    "RunError": "volatility.data.records",
    "check_runs": "volatility.data.check",
    "RunCheck": "volatility.data.check",
    "StateGrid": "volatility.data.grid",
    "TaskView": "volatility.data.taskview",
    "model_for": "volatility.data.models",
    "q_values": "volatility.stats.qvalues",
    "iter_q_values": "volatility.stats.qvalues",
    "q_values_at_states": "volatility.stats.qvalues",
    "greedy_actions": "volatility.stats.metrics",
    "probe_decisions": "volatility.stats.metrics",
    "ensemble_decision": "volatility.stats.metrics",
    "majority_size": "volatility.stats.metrics",
    "decision_changes": "volatility.stats.metrics",
    "change_fraction": "volatility.stats.metrics",
    "policy_churn": "volatility.stats.metrics",
    "policy_churn_on_states": "volatility.stats.metrics",
    "action_change": "volatility.stats.box",
    "moves": "volatility.stats.box",
    "moved_fraction": "volatility.stats.box",
    "critic_disagreement": "volatility.stats.box",
    "probe_policy": "volatility.stats.box",
    "iter_policy_values": "volatility.stats.box",
    "policy_maps": "volatility.stats.box",
    "analyze_continuous": "volatility.stats.analysis",
    "select_window": "volatility.data.windows",
    "parse_window": "volatility.data.windows",
    "NeverSolvedError": "volatility.data.windows",
    "EmptyWindowError": "volatility.data.windows",
    "analyze": "volatility.stats.analysis",
    "analyze_folder": "volatility.report.analysis",
    "Analysis": "volatility.report.analysis",
    "trajectory": "volatility.stats.rollout",
    "slice_change_fraction": "volatility.stats.slices",
    "movie_frames": "volatility.plots.movies",
    "movie": "volatility.plots.movies",
    "write_movie": "volatility.plots.video",
    "plot_features": "volatility.plots.features",
    "format_forgetting": "volatility.stats.curves",
    "evaluation_curves": "volatility.stats.curves",
    "learning_curves": "volatility.stats.curves",
    "solved_fraction": "volatility.stats.curves",
    "choose_runs": "volatility.stats.curves",
    "forgetting_summary": "volatility.stats.curves",
    "plot_learning_curves": "volatility.plots.training",
    "plot_solved_fraction": "volatility.plots.training",
    "plot_runs": "volatility.plots.training",
    "plot_forgetting": "volatility.plots.training",
    "plot_q_surface": "volatility.plots.maps",
    "plot_q_per_action": "volatility.plots.maps",
    "plot_q_difference": "volatility.plots.maps",
    "plot_decision_changes": "volatility.plots.maps",
    "plot_majority_size": "volatility.plots.maps",
    "plot_churn": "volatility.plots.maps",
    "decision_changes_limit": "volatility.plots.maps",
}

__all__ = ["__version__", *_EXPORTS]


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        value = getattr(import_module(_EXPORTS[name]), name)
        globals()[name] = value  # later look-ups skip this function
        return value
    raise AttributeError(f"module 'volatility' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))
