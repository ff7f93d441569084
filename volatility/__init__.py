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
    "open_run": "volatility.run",
    "open_runs": "volatility.run",
    "Run": "volatility.run",
    "RunCollection": "volatility.run",
    "RunError": "volatility.records",
    "check_runs": "volatility.check_cli",
    "RunCheck": "volatility.check_cli",
    "StateGrid": "volatility.grid",
    "q_values": "volatility.qvalues",
    "iter_q_values": "volatility.qvalues",
    "q_values_at_states": "volatility.qvalues",
    "greedy_actions": "volatility.metrics",
    "ensemble_decision": "volatility.metrics",
    "majority_size": "volatility.metrics",
    "decision_changes": "volatility.metrics",
    "change_fraction": "volatility.metrics",
    "policy_churn": "volatility.metrics",
    "policy_churn_on_states": "volatility.metrics",
    "select_window": "volatility.metrics",
    "parse_window": "volatility.metrics",
    "NeverSolvedError": "volatility.metrics",
    "EmptyWindowError": "volatility.metrics",
    "analyze": "volatility.analysis",
    "trajectory": "volatility.movies",
    "slice_change_fraction": "volatility.movies",
    "movie_frames": "volatility.movies",
    "movie": "volatility.movies",
    "write_movie": "volatility.movies",
    "format_forgetting": "volatility.training_plots",
    "evaluation_curves": "volatility.training_plots",
    "learning_curves": "volatility.training_plots",
    "solved_fraction": "volatility.training_plots",
    "choose_runs": "volatility.training_plots",
    "forgetting_summary": "volatility.training_plots",
    "plot_learning_curves": "volatility.training_plots",
    "plot_solved_fraction": "volatility.training_plots",
    "plot_runs": "volatility.training_plots",
    "plot_forgetting": "volatility.training_plots",
    "plot_q_surface": "volatility.plots",
    "plot_q_per_action": "volatility.plots",
    "plot_q_difference": "volatility.plots",
    "plot_decision_changes": "volatility.plots",
    "plot_majority_size": "volatility.plots",
    "plot_churn": "volatility.plots",
    "decision_changes_limit": "volatility.plots",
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
