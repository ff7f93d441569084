"""Decision-space volatility of crowd ensembles of Q-functions.

Reads runs in the documented run format (``docs/run-format.md``), evaluates argmax_a Q over grids
of states for every checkpoint and measures how the decision space moves. The command-line tool
``volatility`` is a thin layer over this package's public functions.
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("crowd-volatility")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0.1.0"

__all__ = ["__version__"]
