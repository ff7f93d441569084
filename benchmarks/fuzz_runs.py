"""The fuzz/property harness at length: damaged stores and hostile run.json files for every run
kind, the contract checked on each (tests/fuzz_cases.py says what it is).

One pristine tiny run per kind (swing-up crowd, pixel crowd, DDPG on Pendulum-v1, SB3 DQN and
TD3 recordings, an s3 store on a moto server) is trained once; then, for every fault class x
kind, hypothesis draws ``--examples`` damaged copies (derandomized: the same cases every time)
and check, summary, analyze, plot and (for the kinds ``volatility train`` makes) ``train
--resume`` run in-process on each. Prints the class x kind table of cases and contract failures,
then every distinct failure signature with one reproduction, and writes it all as JSON.

    python benchmarks/fuzz_runs.py [--examples 6] [--kinds swingup ddpg] [--classes chunk-delete]
                                   [--json benchmarks/results/fuzz_runs.json]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import shutil
import sys
import tempfile
import time
from collections import Counter, defaultdict
from pathlib import Path

from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
import fuzz_cases as fz  # noqa: E402


def fuzz(pristines, cls: str, examples: int, scratch: Path, s3: str | None, cases: list,
         extend_every: int = 3) -> None:
    """Run ``examples`` cases of fault class ``cls`` on the pristine runs (each mutated by its
    own strategy: its own files and run.json), appending to ``cases``."""
    counter = [0]
    strategies = {p.name: fz.class_strategies(p)[cls] for p in pristines}

    @settings(max_examples=examples, deadline=None, derandomize=True, database=None,
              phases=[Phase.generate], suppress_health_check=list(HealthCheck))
    @given(st.data())
    def one(data):
        p = data.draw(st.sampled_from(pristines), label="run")
        m = data.draw(strategies[p.name], label="mutation")
        counter[0] += 1
        folder = scratch / f"case-{len(cases)}"
        try:
            cases.append(fz.run_case(p, m, folder, s3=s3,
                                     extend=counter[0] % extend_every == 0))
        finally:
            shutil.rmtree(folder, ignore_errors=True)

    one()


def report(args, table: dict, cases: list, seconds: float, final: bool) -> None:
    """Write the JSON (after every class, so that a run cut short leaves its results); print
    the table and the signatures when ``final``."""
    classes = sorted({c for c, _ in table}, key=lambda c: min(i for i, (c2, _) in
                                                               enumerate(table) if c2 == c))
    signatures: dict[str, dict] = {}
    counts: Counter = Counter()
    kinds_of: dict[str, set] = defaultdict(set)
    for case in cases:
        for command, fault in case.failures:
            key = fz.signature(command, fault, case.mutation)
            counts[key] += 1
            kinds_of[key].add(case.kind)
            signatures.setdefault(key, {"command": command, "class": case.mutation.cls,
                                        "fault": fault,
                                        "reproduction": fz.reproduction(case, command)})
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({
            "examples_per_class_and_kind": args.examples, "seconds": round(seconds, 1),
            "kinds": args.kinds, "cases": len(cases), "finished": final,
            "table": {f"{c}|{k}": {"cases": v[0], "failing": v[1]} for (c, k), v in
                      table.items()},
            "signatures": [dict(signatures[k], signature=k, count=n,
                                kinds=sorted(kinds_of[k])) for k, n in counts.most_common()],
        }, indent=2, ensure_ascii=True))
    if not final:
        return
    print(f"\ncases / failing cases per fault class x kind ({len(cases)} cases, "
          f"{seconds:.0f} s)\n")
    print("| class | " + " | ".join(args.kinds) + " |")
    print("| --- |" + " --- |" * len(args.kinds))
    for cls in classes:
        cells = [f"{table[cls, k][0]} / {table[cls, k][1]}" if (cls, k) in table else "-"
                 for k in args.kinds]
        print(f"| {cls} | " + " | ".join(cells) + " |")
    totals = [sum(table[c, k][i] for c in classes if (c, k) in table) for k in args.kinds
              for i in (0, 1)]
    print("| all | " + " | ".join(f"{totals[2 * i]} / {totals[2 * i + 1]}"
                                  for i in range(len(args.kinds))) + " |")
    print(f"\n{len(signatures)} distinct failure signatures (command | class | fault):\n")
    for key, n in counts.most_common():
        info = signatures[key]
        print(f"- [{n}x, {','.join(sorted(kinds_of[key]))}] {key}\n    {info['reproduction']}")
    if args.json:
        print(f"\nwritten {args.json}")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--examples", type=int, default=6, help="cases per class x kind (6)")
    parser.add_argument("--kinds", nargs="+", default=list(fz.KINDS), choices=fz.KINDS)
    parser.add_argument("--classes", nargs="+", default=None, help="only these fault classes")
    parser.add_argument("--json", type=Path, default=Path("benchmarks/results/fuzz_runs.json"))
    parser.add_argument("--full-figures", action="store_true",
                        help="save the figures at their own resolution (default: 12 dpi, "
                        "drawn in full but cheaper to encode)")
    args = parser.parse_args(argv)
    started = time.time()
    scratch = Path(tempfile.mkdtemp(prefix="fuzz-runs-"))
    cases: list[fz.Case] = []
    table: dict[tuple[str, str], list[int]] = {}
    try:
        figures = contextlib.nullcontext() if args.full_figures else fz.small_figures()
        with fz.s3_server(scratch) as bucket, figures:
            trained = {}
            for kind in args.kinds:
                t = time.time()
                if kind == "s3" and "swingup" in trained:
                    pristines = fz.as_s3(trained["swingup"])
                else:
                    pristines = fz.train_pristine(kind, scratch / "pristine")
                trained[kind] = pristines
                print(f"{kind}: pristine run(s) in {time.time() - t:.0f} s", flush=True)
                classes = fz.class_strategies(pristines[0])
                for cls in args.classes or classes:
                    if cls not in classes:
                        continue
                    first = len(cases)
                    fuzz(pristines, cls, args.examples, scratch,
                         bucket if kind == "s3" else None, cases)
                    mine = cases[first:]
                    table[cls, kind] = [len(mine), sum(bool(c.failures) for c in mine)]
                    print(f"  {cls:17s} {len(mine):3d} cases, {table[cls, kind][1]:3d} failing",
                          flush=True)
                    for case in mine:
                        for command, fault in case.failures:
                            print(f"    ! {fz.signature(command, fault, case.mutation)}",
                                  flush=True)
                    report(args, table, cases, time.time() - started, final=False)
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    report(args, table, cases, time.time() - started, final=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
