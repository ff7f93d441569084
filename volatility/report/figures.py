"""The figure files of an output folder, drawn (matplotlib Figures, no pyplot) before writing.

* The training figures (``volatility plot``'s files, also in ``volatility analyze``'s folder):
  :func:`draw_training_figures` reads the evaluation records once and draws Figures 1a, 1b, 2
  and the forgetting chart with :mod:`volatility.plots.training`, and the forgetting table
  (``forgetting.md``) with :mod:`volatility.stats.curves`; :func:`write_training_figures`
  writes them into a folder. Which figures a folder gets is chosen by what its evaluation
  records hold, from the table :data:`FIGURE_SETS` (:func:`figure_set`): runs whose records
  hold each episode's rewards (:data:`EPISODE_FIELDS`: DDPG, SB3
  TD3/SAC) get the paper's Figures 4a, 4b and 5 in place of 1a and 1b
  (:func:`draw_episode_figures`, drawn with :mod:`volatility.plots.episodes`), beside the runs
  drawn and the forgetting chart and table.
* The analysis figures (``volatility analyze``'s fig6a-d, fig7a-b and churn):
  :func:`analysis_figures` draws them from the analysis Dataset with :mod:`volatility.plots.maps`;
  :func:`figure_sizes` says which ensemble sizes Figures 6 and 7 show. Box-action runs' figures
  (:func:`box_figures`, in :mod:`volatility.report.box_figures`): the curves per ensemble size
  against updates and the maps, from the tables :data:`BOX_CURVES` and :data:`BOX_MAPS` (which
  variables, labels and colour maps).
* The paper's figure numbers are in the titles and captions of the paper's tasks' runs only
  (:func:`volatility.plots.training.paper_task`); a user's or an SB3 run on an environment of
  its own gets the same figures (and files) titled by what they show.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from volatility.report.box_figures import BOX_CURVES, BOX_MAPS, PLOT_POINTS, box_figures

if TYPE_CHECKING:
    import xarray as xr

__all__ = ["TrainingFigures", "draw_training_figures", "draw_episode_figures", "draw_step_figures",
           "write_training_figures", "save_figures", "paper_names", "EPISODE_FIGURE_NAMES",
           "EPISODE_FIELDS", "FigureSet", "FIGURE_SETS", "figure_set", "analysis_figures",
           "figure_sizes", "box_figures", "BOX_CURVES", "BOX_MAPS", "PLOT_POINTS", "FORMATS",
           "FIGURE_NAMES", "TABLE", "DPI", "SMOOTH"]

FORMATS = ("png", "pdf", "svg")
FIGURE_NAMES = ("fig1a", "fig1b", "fig2", "forgetting")
"""The training figures, each written as ``<name>.<format>``; ``forgetting.md`` comes with them."""
EPISODE_FIGURE_NAMES = ("fig4a", "fig4b", "fig5", "runs", "forgetting")
"""The training figures of runs whose evaluations hold episodes' rewards
(:func:`draw_episode_figures`), with ``forgetting.md``."""
EPISODE_FIELDS = ("episode", "rewards")
"""What a run's evaluation records hold for the episode figures: the training ``episode`` each
was made at and ``rewards``, the reward of each step of the evaluation episode (Figure 5's
histograms are over them). DDPG and the SB3 TD3/SAC/DDPG recordings write them."""
TABLE = "forgetting.md"
DPI = 120
"""The resolution every figure file is saved at."""
SMOOTH = 10
"""Figure 1a's default rolling mean, in evaluations: single evaluations are too noisy to read."""


# --- the training figures (from the evaluation records) ----------------------------------------


@dataclass
class TrainingFigures:
    """The drawn figures and the text that goes with them, before anything is written."""

    figures: dict[str, Any]
    """File name -> matplotlib Figure."""
    texts: dict[str, str]
    """File name -> text (``forgetting.md``)."""
    captions: dict[str, str]
    """File name -> one-line caption, for every file."""
    chosen: dict[int, list[int]]
    """Figure 2: ensemble size -> the seeds drawn."""
    table: str
    """The forgetting table (Markdown)."""
    notes: list[str] = field(default_factory=list)
    solutions: dict[int, list[tuple[str, int]]] = field(default_factory=dict)
    """Figure 5 (DDPG runs): ensemble size -> the solutions drawn, (run, episode)."""
    numbered: bool = True
    """Whether the figures carry the paper's numbers (runs of the paper's tasks)."""

    @property
    def files(self) -> list[str]:
        """Every file name, in the order written (the captions' order)."""
        return list(self.captions)


def draw_training_figures(runs: Any, fmt: str = "png", choice_seed: int = 2019, n: int = 4,
                          *, smooth: int = SMOOTH, progress: bool = False) -> TrainingFigures:
    """Read the runs once and draw every training figure (no pyplot; safe on any backend): the
    figures of :func:`figure_set` (with their defaults for the options only a set has).
    Raises :class:`volatility.data.records.RunError` or ``ValueError`` on bad input.
    """
    import xarray as xr

    if not isinstance(runs, (str, Path, xr.Dataset)):
        runs = list(runs)  # read twice below: an iterator would be spent
    return figure_set(runs).draw(runs, fmt, choice_seed, n, smooth=smooth, progress=progress)


def draw_step_figures(runs: Any, fmt: str = "png", choice_seed: int = 2019, n: int = 4, *,
                      smooth: int = SMOOTH, progress: bool = False,
                      numbered: bool | None = None) -> TrainingFigures:
    """The training figures against training steps (no pyplot; safe on any backend): Figures
    1a, 1b, 2 (under the paper's names for the task, :func:`paper_names`), the forgetting chart
    and ``forgetting.md``; ``runs`` may be :func:`volatility.stats.curves.evaluation_curves`'
    Dataset. ``numbered``: the paper's figure numbers in the titles and captions (default: on
    the paper's tasks, :func:`volatility.plots.training.paper_task`; the files keep their
    names). Raises :class:`volatility.data.records.RunError` or ``ValueError`` on bad input.
    """
    from matplotlib.figure import Figure

    from volatility.plots import training as tp
    from volatility.stats import curves as tc

    if fmt not in FORMATS:
        raise ValueError(f"format {fmt!r} is not one of {', '.join(FORMATS)}")
    if n < 1:
        raise ValueError(f"the runs drawn per size for Figure 2 must be at least 1, got {n}")
    curves = tc.evaluation_curves(runs, progress=progress)
    task = tc.curves_task(curves)
    numbered = tp.paper_task(task) if numbered is None else bool(numbered)
    sizes = sorted({int(s) for s in curves["ensemble_size"].values})
    figures, captions = {}, {}

    def caption(number: str, text: str) -> str:
        return f"Figure {number}: {text}" if numbered else text[:1].upper() + text[1:]

    figure = Figure(figsize=(7.5, 4.6), layout="constrained")
    tp.plot_learning_curves(curves, ax=figure.add_subplot(), smooth=smooth, numbered=numbered)
    figures[f"fig1a.{fmt}"] = figure
    smoothing = f" (rolling mean over {smooth} evaluations)" if smooth > 1 else ""
    captions[f"fig1a.{fmt}"] = caption("1a", "mean evaluation return per ensemble size, 95% "
                                       f"bootstrap band over runs{smoothing}")

    figure = Figure(figsize=(7.5, 4.6), layout="constrained")
    tp.plot_solved_fraction(curves, ax=figure.add_subplot(), numbered=numbered)
    figures[f"fig1b.{fmt}"] = figure
    captions[f"fig1b.{fmt}"] = caption("1b", "fraction of runs solved against training steps")

    panels = tc.figure2_sizes(curves)
    figure = Figure(figsize=(6.2 * len(panels), 4.6), layout="constrained")
    axes = figure.subplots(1, len(panels), sharey=True, squeeze=False)[0]
    chosen = {}
    for ax, size in zip(axes, panels):
        tp.plot_runs(curves, size, n, choice_seed, ax=ax, numbered=numbered)
        chosen[size] = ax.chosen_seeds
    for ax in axes[1:]:
        ax.set_ylabel("")
        ax.tick_params(labelleft=True)
    figures[f"fig2.{fmt}"] = figure
    captions[f"fig2.{fmt}"] = caption("2", "evaluation returns of runs drawn at random, "
                                      + " and ".join(f"N_e = {s}" for s in panels))

    summary = tc.forgetting_summary(curves)
    figure = Figure(figsize=(6.6, 4.4), layout="constrained")
    tp.plot_forgetting(summary, ax=figure.add_subplot())
    figures[f"forgetting.{fmt}"] = figure
    captions[f"forgetting.{fmt}"] = ("forgetting: fraction of post-solve evaluations below "
                                     "half the threshold per ensemble size")

    table = tc.format_forgetting(summary)
    texts = {TABLE: _table_file(table, curves)}
    captions[TABLE] = "forgetting table (Markdown): solving and forgetting per ensemble size"
    notes = _training_notes(curves, sizes)
    if not numbered:
        notes = [note.replace("Figure 2", "the runs-drawn figure") for note in notes]
    drawn = TrainingFigures(figures, texts, captions, chosen, table, notes, numbered=numbered)
    return paper_names(drawn, task, fmt) if numbered else drawn


def draw_episode_figures(runs: Any, fmt: str = "png", choice_seed: int = 2019, n: int = 4, *,
                         smooth: int = SMOOTH, solutions_after: int | None = None,
                         solutions: int | None = None, progress: bool = False
                         ) -> TrainingFigures:
    """The training figures against training episodes, of runs whose evaluation records hold
    each episode's rewards (no pyplot; safe on any backend): ``fig4a`` (mean
    evaluation return per ensemble size against training episodes, bootstrap band; ``smooth``
    as Figure 1a's), ``fig4b`` (fraction of runs solved against episodes), ``fig5`` (per
    size, the histogram of the reward per step of ``solutions`` solutions, default 10, found
    after ``solutions_after`` training episodes, default the paper's 1000 on its walker and 0
    on another environment, drawn with ``default_rng(choice_seed)``), ``runs`` (``n`` runs
    drawn per size, against steps, as Figure 2), ``forgetting`` and ``forgetting.md``;
    :data:`EPISODE_FIGURE_NAMES`. The paper's figure numbers are in the titles and captions of
    its walker's runs only (:func:`volatility.plots.training.paper_task`).
    Raises :class:`volatility.data.records.RunError` or ``ValueError`` on bad input.
    """
    from matplotlib.figure import Figure

    from volatility.plots import episodes as dp
    from volatility.plots.training import paper_task
    from volatility.stats import episodes as td
    from volatility.stats.curves import curves_task, evaluation_curves

    after = td.SOLUTIONS_AFTER if solutions_after is None else int(solutions_after)
    drawn_per_size = td.SOLUTIONS_DRAWN if solutions is None else int(solutions)
    if drawn_per_size < 1:
        raise ValueError(f"the solutions drawn per size for Figure 5 must be at least 1, got "
                         f"{drawn_per_size}")
    if fmt not in FORMATS:
        raise ValueError(f"format {fmt!r} is not one of {', '.join(FORMATS)}")
    curves = td.episode_curves(runs, after, progress=progress)
    steps = evaluation_curves(runs, progress=progress)
    numbered = paper_task(curves_task(steps), curves.attrs.get("env_id"))
    if solutions_after is None and not numbered:  # another environment: every solution
        after = 0
        curves = td.episode_curves(runs, after)
    # Figure 2's runs drawn and the forgetting chart and table, as for every learner
    base = draw_step_figures(steps, fmt, choice_seed, n, smooth=smooth, numbered=numbered)
    figures, captions = {}, {}
    figure = Figure(figsize=(7.5, 4.6), layout="constrained")
    dp.plot_episode_returns(curves, ax=figure.add_subplot(), smooth=smooth, numbered=numbered)
    title = td.env_title(curves)
    named = f", {title}" if title else ""

    def caption(number: str, text: str) -> str:
        if numbered:
            return f"Figure {number}{named}: {text}"
        return f"{title}: {text}" if title else text[:1].upper() + text[1:]

    figures[f"fig4a.{fmt}"] = figure
    smoothing = f" (rolling mean over {smooth} evaluations)" if smooth > 1 else ""
    captions[f"fig4a.{fmt}"] = caption("4a", "mean evaluation return per ensemble size "
                                       "against training episodes, 95% bootstrap band over "
                                       f"runs{smoothing}")
    figure = Figure(figsize=(7.5, 4.6), layout="constrained")
    dp.plot_episode_solved(curves, ax=figure.add_subplot(), numbered=numbered)
    figures[f"fig4b.{fmt}"] = figure
    captions[f"fig4b.{fmt}"] = caption("4b", "fraction of runs solved against training "
                                       "episodes")
    hist = td.reward_histograms(curves, drawn_per_size, choice_seed)
    sizes = [int(s) for s in hist["ensemble_size"].values]
    figure = Figure(figsize=(max(3.6 * len(sizes) + 0.8, 7.5), 4.0), layout="constrained")
    axes = figure.subplots(1, len(sizes), sharex=True, sharey=True, squeeze=False)[0]
    dp.plot_reward_histograms(hist, axes=axes)
    for ax in axes[1:]:
        ax.tick_params(labelleft=True)
    efficiency = (f"Fig. 5: solution efficiency{named}" if numbered
                  else f"Solution efficiency{named}")
    figure.suptitle(f"{efficiency}\nreward per step of up to "
                    f"{drawn_per_size} solutions per N_e found after episode {after} (drawn "
                    f"with default_rng({choice_seed}))", fontsize="medium")
    figures[f"fig5.{fmt}"] = figure
    captions[f"fig5.{fmt}"] = caption("5", f"histograms of the reward per step of "
                                      f"{drawn_per_size} solutions per ensemble size found "
                                      f"after {after} episodes")
    figure5 = "Figure 5" if numbered else "solution efficiency"
    chosen_solutions, notes = {}, []
    for k, size in enumerate(sizes):
        used = int(hist["drawn"].values[k])
        chosen_solutions[size] = [(str(hist["chosen_run"].values[k, i]),
                                   int(hist["chosen_episode"].values[k, i]))
                                  for i in range(used)]
        available = int(hist["available"].values[k])
        if available == 0:
            notes.append(f"{figure5}: N_e = {size} has no solution after episode {after}"
                         + (" (shorter runs: a lower threshold, volatility plot "
                            "--solutions-after)" if after else ""))
        elif available < drawn_per_size:
            notes.append(f"{figure5}: N_e = {size} has {available} solution(s) after episode "
                         f"{after}, fewer than {drawn_per_size}: all are shown")
    if curves.attrs.get("unrewarded"):
        notes.append(f"{figure5}: {curves.attrs['unrewarded']} solved evaluation(s) have no "
                     "rewards recorded and were left out")
    rest = {k: v for k, v in base.captions.items() if not k.startswith(("fig1a.", "fig1b."))}
    figures.update({k: v for k, v in base.figures.items() if k in rest})
    captions.update({k.replace("fig2.", "runs.") if k.startswith("fig2.") else k:
                     v.replace("Figure 2:", "runs drawn:", 1) for k, v in rest.items()})
    figures = {k.replace("fig2.", "runs.") if k.startswith("fig2.") else k: v
               for k, v in figures.items()}
    base_notes = [note.replace("Figure 2", "the runs-drawn figure") for note in base.notes]
    return TrainingFigures(figures, dict(base.texts), captions, dict(base.chosen), base.table,
                           base_notes + notes, chosen_solutions, numbered=numbered)


@dataclass(frozen=True)
class FigureSet:
    """One set of training figures and what chooses it: the fields a run's evaluation records
    hold (its first record; every field of :attr:`fields`)."""

    name: str
    fields: tuple[str, ...]
    """The evaluation-record fields a run needs for these figures (``()``: any run)."""
    files: tuple[str, ...]
    """The figure files, without the format (``forgetting.md`` comes with every set)."""
    draw: Callable[..., TrainingFigures]
    """``draw(runs, fmt, choice_seed, n, *, smooth, progress, **options)``."""
    options: tuple[str, ...] = ()
    """The keyword options of :attr:`draw` beyond those every set takes."""


FIGURE_SETS = (
    FigureSet("episodes", EPISODE_FIELDS, EPISODE_FIGURE_NAMES, draw_episode_figures,
              ("solutions_after", "solutions")),
    FigureSet("steps", (), FIGURE_NAMES, draw_step_figures),
)
"""The sets of training figures, the first whose :attr:`FigureSet.fields` a run's evaluation
records hold chosen (:func:`figure_set`): the episode axis where the records hold each
episode's rewards, else the step axis (whose files :func:`paper_names` may rename)."""


def figure_set(runs: Any) -> FigureSet:
    """The :data:`FIGURE_SETS` entry of the runs (a folder, a RunCollection, Runs; a Dataset of
    :func:`volatility.stats.curves.evaluation_curves` is the step set's), chosen by what their
    first evaluation records hold; runs without a record yet go with the others. Runs whose
    records choose different sets are a one-line ``ValueError`` (plot them one folder each).
    """
    import xarray as xr

    from volatility.stats.episodes import record_fields

    if isinstance(runs, xr.Dataset):
        return FIGURE_SETS[-1]
    chosen: dict[str, list[str]] = {}
    for name, fields in record_fields(runs):
        if fields is not None:
            entry = next(s for s in FIGURE_SETS if set(s.fields) <= fields)
            chosen.setdefault(entry.name, []).append(name)
    if len(chosen) > 1:
        (first, names), *rest = sorted(chosen.items(), key=lambda kv: -len(kv[1]))
        others = sum(len(v) for _, v in rest)
        raise ValueError(f"the runs mix {len(names)} run(s) with the {first} figures ({names[0]}"
                         f", ...) with {others} other(s) ({', '.join(k for k, _ in rest)}), "
                         "whose figures differ: plot each kind of run on its own (one folder "
                         "each)")
    return next((s for s in FIGURE_SETS if s.name in chosen), FIGURE_SETS[-1])


def paper_names(drawn: TrainingFigures, task: str, fmt: str) -> TrainingFigures:
    """The drawn training figures under the paper's names for ``task``
    (:func:`volatility.plots.training.figure_numbers`): the pixel swing-up's learning curves
    are ``fig3``, its solved fraction ``fig4b`` and its runs drawn ``runs`` (the paper has no
    Figure 2 for it); the low-dimensional swing-up's files keep ``fig1a``, ``fig1b``, ``fig2``.
    """
    from volatility.plots.training import figure_numbers
    from volatility.stats.curves import task_title

    numbers = figure_numbers(task)
    if numbers == figure_numbers(""):
        return drawn
    names = {f"fig1a.{fmt}": (numbers["learning"], "Figure 1a"),
             f"fig1b.{fmt}": (numbers["solved"], "Figure 1b"),
             f"fig2.{fmt}": (numbers["runs"], "Figure 2")}
    title = task_title(task)

    def rename(name: str) -> str:
        if name not in names:
            return name
        number = names[name][0]
        return f"fig{number}.{fmt}" if number else f"runs.{fmt}"

    def caption(name: str, text: str) -> str:
        if name not in names:
            return text
        number, old = names[name]
        what = text.split(": ", 1)[1] if text.startswith(old) else text
        head = f"Figure {number}" if number else "runs drawn"
        return f"{head} ({title}): {what}"

    return TrainingFigures(
        figures={rename(k): v for k, v in drawn.figures.items()}, texts=dict(drawn.texts),
        captions={rename(k): caption(k, v) for k, v in drawn.captions.items()},
        chosen=drawn.chosen, table=drawn.table, notes=list(drawn.notes))


def _table_file(table: str, curves: xr.Dataset) -> str:
    threshold = curves.attrs.get("solved_threshold")
    half = f"{threshold / 2:g}" if threshold is not None else "half the threshold"
    solved = f"{threshold:g}" if threshold is not None else "the run's threshold"
    return (f"# Solving and catastrophic forgetting ({curves.sizes['run']} runs)\n\n{table}\n\n"
            f"A run solves at its first evaluation return >= {solved}. Post-solve evaluations "
            f"are those after the first solving one; a forgetting event is a post-solve "
            f"evaluation below {half}, and every one counts. The forgetting fraction is the "
            "forgetting events over the post-solve evaluations of all runs of the size.\n")


def _training_notes(curves: xr.Dataset, sizes: list[int]) -> list[str]:
    notes = list(json.loads(curves.attrs.get("skipped", "[]")))
    status = curves["status"].values
    diverged = [str(r) for r, s in zip(curves["run"].values, status) if s == "diverged"]
    if diverged:  # stopped at a non-finite update: nothing after it was kept
        notes.append(f"{len(diverged)} run(s) diverged ({', '.join(diverged[:3])}"
                     f"{', ...' if len(diverged) > 3 else ''}): plotted up to their last "
                     "evaluation before the divergence; returns after it are not shown")
    unfinished = [str(r) for r, s in zip(curves["run"].values, status)
                  if s not in ("complete", "diverged")]
    if unfinished:
        notes.append(f"{len(unfinished)} run(s) not complete ({', '.join(unfinished[:3])}"
                     f"{', ...' if len(unfinished) > 3 else ''}): plotted up to their last flush")
    if 1 not in sizes:
        notes.append(f"there are no N_e = 1 runs: Figure 2's first panel shows N_e = {sizes[0]}")
    if len(sizes) == 1:
        notes.append(f"only N_e = {sizes[0]} was found, so Figure 2 has one panel")
    last = curves["last_step"].values
    if last.min() != last.max():
        notes.append(f"runs end at different steps ({last.min()} to {last.max()}): the mean "
                     "curves are over the runs with an evaluation at each step")
    return notes


def save_figures(drawn: TrainingFigures, folder: Path) -> None:
    """Write the drawn figures and texts into the existing ``folder`` (directly)."""
    for name, figure in drawn.figures.items():
        figure.savefig(folder / name, dpi=DPI)
    for name, text in drawn.texts.items():
        (folder / name).write_text(text)


def write_training_figures(runs: Any, folder: str | Path, fmt: str = "png",
                           choice_seed: int = 2019, n: int = 4, *,
                           smooth: int = SMOOTH) -> dict[str, str]:
    """Draw the training figures and write them into the existing ``folder``.

    Writes ``fig1a``, ``fig1b``, ``fig2`` and ``forgetting`` as ``.<fmt>`` and
    ``forgetting.md``, directly (the caller makes that atomic if it needs to). Returns file
    name -> one-line caption. ``smooth``: Figure 1a's rolling mean, in evaluations.
    Raises :class:`volatility.data.records.RunError` or ``ValueError``.
    """
    drawn = draw_training_figures(runs, fmt, choice_seed, n, smooth=smooth)
    save_figures(drawn, Path(folder))
    return dict(drawn.captions)


# --- the analysis figures (from the analysis Dataset) ------------------------------------------


def figure_sizes(ds: xr.Dataset, numbered: bool = True) -> tuple[int, int, list[str]]:
    """Figure 6's ensemble size (1, else the smallest analysed), Figure 7's (the largest) and
    the notes that say why, where that is not N_e = 1 and another size (``numbered``: the notes
    name the paper's figures; else the maps by what they show)."""
    from volatility.plots.maps import default_ensemble_size

    small = default_ensemble_size(ds)
    large = default_ensemble_size(ds, largest=True)
    notes = []
    if small != 1:
        sizes = [int(s) for s in ds["ensemble_size"].values]
        why = ("there are no N_e = 1 runs" if 1 not in sizes
               else "every N_e = 1 run was left out")
        maps = "Figure 6 (fig6a-d) shows" if numbered else "The Q and decision maps show"
        notes.append(f"{maps} N_e = {small}, the smallest ensemble size analysed: {why}")
    if large == small:
        figures = ("Figures 6 and 7 show" if numbered
                   else "the Q maps and the majority-vote maps show")
        notes.append(f"only N_e = {small} was analysed, so {figures} the same runs")
    return small, large, notes


def analysis_figures(ds: xr.Dataset, small: int, large: int, numbered: bool = True) -> dict:
    """Figures 6a-d (N_e = ``small``), 7a-b (N_e = ``large``; 6d and 7b on one colour scale) and
    the churn plot by file name (matplotlib Figures, no pyplot: safe on any backend);
    ``numbered``: the paper's figure numbers in the titles."""
    from matplotlib.figure import Figure

    from volatility.plots import maps as plots

    def new(size: tuple[float, float] = (6.4, 4.8)) -> tuple[Figure, object]:
        figure = Figure(figsize=size, layout="constrained")
        return figure, figure.add_subplot()

    out = {}
    figure, ax = new()
    plots.plot_q_surface(ds, small, ax=ax, numbered=numbered)
    out["fig6a.png"] = figure
    actions = ds.sizes["action"]
    figure = Figure(figsize=(4.2 * actions + 1.2, 4.4), layout="constrained")
    axes = figure.subplots(1, actions, sharex=True, sharey=True, squeeze=False)[0]
    plots.plot_q_per_action(ds, small, axes=axes, numbered=numbered)
    out["fig6b.png"] = figure
    figure, ax = new()
    plots.plot_q_difference(ds, small, ax=ax, numbered=numbered)
    out["fig6c.png"] = figure
    vmax = plots.decision_changes_limit(ds, small, large)
    figure, ax = new()
    plots.plot_decision_changes(ds, small, ax=ax, vmax=vmax, figure="6d",
                                numbered=numbered)
    out["fig6d.png"] = figure
    figure, ax = new()
    plots.plot_majority_size(ds, large, ax=ax, numbered=numbered)
    out["fig7a.png"] = figure
    figure, ax = new()
    plots.plot_decision_changes(ds, large, ax=ax, vmax=vmax, figure="7b",
                                numbered=numbered)
    out["fig7b.png"] = figure
    figure, ax = new((7.0, 4.2))
    updates = ds.sizes["window_update"]
    plots.plot_churn(ds, ax=ax, log="auto", smooth=max(1, updates // 100))
    out["churn.png"] = figure
    return out
