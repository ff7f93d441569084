"""``volatility features RUN``: Figure 10, the feature maps of a pixel run's convolutional layers.

A thin layer over :func:`volatility.plot_features`: options are checked and the run opened before
anything is computed; the figure is drawn, then written beside its destination and renamed into
place (:func:`volatility.data.outputs.staged_file`) while this process holds the writer lock of
the destination's folder (the one ``analyze``, ``plot`` and ``movie`` hold). Every refusal is one
line (exit 2): a run that is not a pixel (``cnn``) run, an update without weights, a bad time or
feature, an unwritable destination.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from volatility.errors import UsageError

__all__ = ["add_parser", "run_features", "default_output", "FORMATS"]

FORMATS = ("png", "pdf", "svg")
MAX_TIME = 2000
"""The latest time step: one evaluation episode."""


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Add the ``features`` subcommand to ``subparsers`` (of
    :func:`volatility.cli.main.build_parser`)."""
    from volatility.cli.flags import output_path

    features = subparsers.add_parser(
        "features",
        help="Figure 10: a pixel run's input frames and feature maps of its convolutional layers",
        description="For one frame pair the agent saw (a time step of the greedy rollout of a "
        "checkpoint from the start state; by default where the pole rotates fastest in the "
        "first 200 steps), draw the two grey input frames and two feature maps (activations "
        "after ReLU) of each convolutional layer: by default the first and the last feature of "
        "each (features 1 and 20 of layer 1, 1 and 40 of layer 2, as in the paper). Only runs "
        "of the pixel swing-up (decision model cnn) have them.",
    )
    features.add_argument("run", help="a pixel run directory (task swingup-pixels)")
    features.add_argument("--update", default="last", metavar="last|N",
                          help="the checkpoint: last (default: the last with weights) or an "
                          "update index whose weights are kept (negative counts from the end)")
    features.add_argument("--time", type=int, default=None, metavar="T",
                          help="the time step of the greedy rollout whose frame pair is shown "
                          "(0 = the start state; default: where the pole rotates fastest in "
                          "the first 200 steps)")
    features.add_argument("--features", nargs="+", default=None, metavar="A,B",
                          help="per convolutional layer, the features to show, 1-based "
                          "(default 1,20 1,40)")
    features.add_argument("--out", default=None, metavar="FILE", type=output_path,
                          help="the figure file (.png, .pdf or .svg), or an existing folder for "
                          "the default name (default: analysis/ beside RUN, "
                          "fig10-<run>.png)")
    features.set_defaults(handler=run_features)
    return features


def default_output(run: Any, fmt: str = "png") -> Path:
    """``<folder of the run>/analysis/fig10-<run>.<fmt>``."""
    return run.path.absolute().parent / "analysis" / f"fig10-{run.name}.{fmt}"


def _update(text: str) -> int | str:
    if text == "last":
        return text
    try:
        return int(text)
    except ValueError:
        raise UsageError(f"--update {text!r}: give last or an update index such as 1500 or "
                         "-1") from None


def _features(values: list[str] | None) -> tuple[tuple[int, ...], ...] | None:
    if values is None:
        return None
    out = []
    for value in values:
        try:
            layer = tuple(int(v) - 1 for v in value.split(","))
        except ValueError:
            raise UsageError(f"--features {value!r}: give 1-based feature numbers per layer, "
                             "such as 1,20 1,40") from None
        if min(layer) < 0:
            raise UsageError(f"--features {value!r}: features are numbered from 1")
        out.append(layer)
    return tuple(out)


def _destination(given: str | None, run: Any) -> tuple[Path, str]:
    from volatility.data.outputs import unwritable_folder

    out = Path(given) if given else None
    if out is not None and out.is_dir():
        out = out / default_output(run).name
    if out is None:
        out = default_output(run)
    fmt = out.suffix.lstrip(".").lower()
    if fmt not in FORMATS:
        endings = ", ".join(f".{f}" for f in FORMATS)
        raise UsageError(f"--out {given!r}: the file must end in {endings} (or give an existing "
                         "folder)")
    if out.exists() and not out.is_file():
        raise UsageError(f"--out {out} exists and is not a file: choose another --out")
    problem = unwritable_folder(out.parent)
    if problem:
        raise UsageError(f"--out {out}: {problem.removeprefix('--out ')}: choose another --out")
    return out, fmt


def run_features(args: argparse.Namespace) -> int:
    """Run ``volatility features`` (``args`` from :func:`volatility.cli.main.build_parser`)."""
    from volatility.data.outputs import output_lock, staged_file
    from volatility.data.records import RunError, printable
    from volatility.data.runs import open_run
    from volatility.plots.features import FEATURES, plot_features

    update = _update(args.update)
    features = _features(args.features)
    if args.time is not None and not 0 <= args.time <= MAX_TIME:
        raise UsageError(f"--time must lie in 0..{MAX_TIME} (one evaluation episode), got "
                         f"{args.time}")
    try:
        run = open_run(args.run)
        if not run.decision_model.feature_maps:
            raise UsageError(f"{run.name} is not a pixel run: its decision model is "
                             f"{run.decision_model.kind!r}, and feature maps need a "
                             "convolutional one (cnn: the runs of swingup-pixels)")
    except RunError as error:
        raise UsageError(str(error)) from None
    out, fmt = _destination(args.out, run)
    with output_lock(out.parent):
        try:
            figure = plot_features(run, update, time=args.time,
                                   features=features if features is not None else FEATURES)
        except (RunError, ValueError) as error:
            raise UsageError(str(error)) from None
        except OSError as error:  # reading the run's stores
            raise UsageError(f"cannot read {run.path} ({error.strerror or error}): a read "
                             "error; nothing was written") from None
        try:
            with staged_file(out, suffix=f".{fmt}") as temporary:
                figure.savefig(temporary, format=fmt, dpi=120)
        except OSError as error:
            raise UsageError(f"cannot write {out} ({error.strerror or error}); nothing was "
                             "written: choose another --out or free some space") from None
    info = figure.features_info
    where = info["where"].replace("\n", ": ")
    print(printable(f"wrote {out}: update {info['update']}, {where}"))
    return 0
