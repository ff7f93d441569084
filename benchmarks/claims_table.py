"""The reproduction's table against the paper's Figure 1 and 2 claims, with uncertainty.

For every ensemble size below RUNS (and each PEER folder, as extra rows), over its runs:

* solved by each ``--by`` step (the paper: every crowd by 1.7e5; 29 of 30 single learners by 3e5);
* the median first-solve step;
* the mean evaluation return over the last 5e4 steps, with a 95% bootstrap interval over runs;
* its difference from N_e = ``--reference`` (default 5; the paper: "little gain after N_e = 5"),
  with a 95% bootstrap interval (runs resampled within each size, independently);
* forgetting: runs with at least one forgetting evaluation, the events, and the events as a
  fraction of the evaluations after the first solve (volatility.stats.summary's definitions).

It reads only volatility's public run reader, so it works on any runs ``volatility summary``
reads. Prints a Markdown table and writes JSON.

    python benchmarks/claims_table.py runs/full30 [--peer runs/sb3-peer] [--by 170000 300000]
        [--reference 5] [--json benchmarks/results/claims_full30.json]
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

from volatility.data.records import evaluation_dataset, find_runs
from volatility.stats.curves import _bootstrap_means
from volatility.stats.summary import summarize_run

BOOTSTRAP = 10_000
"""Bootstrap resamples for every interval."""


def per_run(root: Path, final_window: int) -> dict[str, list[dict]]:
    """Ensemble size -> one dict per run below ``root``."""
    rows: dict[str, list[dict]] = defaultdict(list)
    for path in find_runs(root):
        ev = evaluation_dataset(path)
        s = summarize_run(ev, final_window)
        post = (0 if s.first_solve_step is None
                else int((ev["step"].values > s.first_solve_step).sum()))
        rows[s.ensemble_size].append(dict(seed=s.seed, first_solve=s.first_solve_step,
                                          final_return=s.final_return,
                                          forgetting=s.forgetting_events, post_solve=post,
                                          last_step=s.last_step))
    return rows


def algorithm(folder: Path) -> str:
    """The ``algorithm`` of the first run below ``folder`` (its run.json)."""
    first = find_runs(folder)
    if not first:
        return "?"
    return str(json.loads((first[0] / "run.json").read_text()).get("algorithm", "?"))


def bootstrap_mean(values: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """``BOOTSTRAP`` resampled means of ``values`` (runs drawn with replacement), by the same
    resampling as Figure 1a's band (:mod:`volatility.stats.curves`)."""
    return _bootstrap_means(values[:, None], BOOTSTRAP, rng)[:, 0]


def table(groups: dict[str, list[dict]], by: list[int], reference: str | None) -> list[dict]:
    """One row per label, in order, with the intervals."""
    rng = np.random.default_rng(2019)
    boots = {k: bootstrap_mean(np.array([r["final_return"] for r in v]), rng)
             for k, v in groups.items()}
    out = []
    for label, runs in groups.items():
        finals = np.array([r["final_return"] for r in runs])
        firsts_all = [r["first_solve"] for r in runs]
        firsts = [f for f in firsts_all if f is not None]
        row = dict(label=label, runs=len(runs),
                   solved_by={str(b): sum(f is not None and f <= b for f in firsts_all)
                              for b in by},
                   median_first_solve=float(np.median(firsts)) if firsts else None,
                   final_return=float(finals.mean()),
                   final_return_ci=[float(q) for q in np.percentile(boots[label], [2.5, 97.5])],
                   forgetting_runs=sum(r["forgetting"] > 0 for r in runs),
                   forgetting_events=sum(r["forgetting"] for r in runs),
                   post_solve_evals=sum(r["post_solve"] for r in runs),
                   last_step=min(r["last_step"] for r in runs))
        row["forgetting_fraction"] = (row["forgetting_events"] / row["post_solve_evals"]
                                      if row["post_solve_evals"] else float("nan"))
        if reference is not None and reference in boots and label != reference:
            diff = boots[label] - boots[reference]
            row["vs_reference"] = float(finals.mean() - boots[reference].mean())
            row["vs_reference_ci"] = [float(q) for q in np.percentile(diff, [2.5, 97.5])]
        out.append(row)
    return out


def markdown(rows: list[dict], by: list[int], reference: str | None) -> str:
    head = (["", "runs"] + [f"solved by {b:.2g}" for b in by]
            + ["median first solve", "mean return, last 5e4 (95% CI)"]
            + ([f"minus {reference} (95% CI)"] if reference is not None else [])
            + ["runs that forgot", "forgetting evals", "post-solve evals below 900"])
    lines = ["| " + " | ".join(head) + " |", "|" + " --- |" * len(head)]
    for r in rows:
        lo, hi = r["final_return_ci"]
        vs = "-"
        if "vs_reference" in r:
            vlo, vhi = r["vs_reference_ci"]
            vs = f"{r['vs_reference']:+.0f} ({vlo:+.0f} to {vhi:+.0f})"
        med = "-" if r["median_first_solve"] is None else f"{r['median_first_solve']:.0f}"
        cells = ([r["label"], str(r["runs"])]
                 + [f"{r['solved_by'][str(b)]}/{r['runs']}" for b in by]
                 + [med, f"{r['final_return']:.0f} ({lo:.0f} to {hi:.0f})"]
                 + ([vs] if reference is not None else [])
                 + [f"{r['forgetting_runs']}/{r['runs']}", str(r["forgetting_events"]),
                    (f"{100 * r['forgetting_fraction']:.1f}% of {r['post_solve_evals']}"
                     if r["post_solve_evals"] else "- (none solved)")])
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("runs", type=Path, help="a folder of runs (one row per ensemble size)")
    p.add_argument("--peer", type=Path, action="append", default=[],
                   help="a folder of peer runs: rows labelled by algorithm and folder (repeatable)")
    p.add_argument("--by", type=int, nargs="+", default=[170_000, 300_000],
                   help="report solving by these steps (default 170000 300000)")
    p.add_argument("--reference", type=int, default=5,
                   help="the ensemble size the late returns are compared with (default 5)")
    p.add_argument("--final-window", type=int, default=50_000,
                   help="steps at the end over which the mean return is taken (50000)")
    p.add_argument("--json", type=Path, default=Path("benchmarks/results/claims.json"),
                   help="where to write the rows (default benchmarks/results/claims.json)")
    a = p.parse_args(argv)
    for folder in [a.runs, *a.peer]:
        if not folder.is_dir():
            print(f"claims_table: {folder} is not a folder of runs; give the --out of a "
                  f"volatility train", file=sys.stderr)
            return 2
    groups: dict[str, list[dict]] = {}
    try:
        for size, runs in sorted(per_run(a.runs, a.final_window).items()):
            groups[f"N_e = {size}"] = runs
        for folder in a.peer:
            for size, runs in sorted(per_run(folder, a.final_window).items()):
                groups[f"{algorithm(folder)}, N_e = {size} ({folder.name})"] = runs
    except (OSError, ValueError, KeyError) as error:
        print(f"claims_table: a run could not be read ({type(error).__name__}: {error}); "
              f"run volatility check on the folder", file=sys.stderr)
        return 2
    if not groups:
        print(f"claims_table: no runs below {a.runs}", file=sys.stderr)
        return 2
    reference = f"N_e = {a.reference}"
    reference = reference if reference in groups else None
    rows = table(groups, a.by, reference)
    print(markdown(rows, a.by, reference))
    print(f"(intervals: {BOOTSTRAP} bootstrap resamples of the runs, "
          f"numpy default_rng(2019))")
    a.json.parent.mkdir(parents=True, exist_ok=True)
    a.json.write_text(json.dumps(dict(runs=str(a.runs), peers=[str(x) for x in a.peer],
                                      by=a.by, reference=reference, rows=rows), indent=1))
    print(f"wrote {a.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
