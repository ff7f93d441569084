"""Progress bars: notebook widgets where Jupyter can show them, text bars otherwise."""

from __future__ import annotations

from typing import Any


def progress_bar(iterable: Any = None, *, enabled: bool = True, **options: Any):
    """A tqdm bar; ``enabled=False`` gives a silent one (no widget, no warning in Jupyter).

    ``tqdm.auto`` picks the notebook widget inside Jupyter, which warns when ipywidgets is not
    installed; then, and whenever the bar is off, the plain text bar is used.
    """
    from tqdm import tqdm as text_bar

    if not enabled:
        return text_bar(iterable, disable=True, **options)
    try:
        import ipywidgets  # noqa: F401
    except ImportError:
        return text_bar(iterable, **options)
    from tqdm.auto import tqdm

    return tqdm(iterable, **options)
