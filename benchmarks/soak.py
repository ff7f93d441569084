"""Soak: K ``kill -9`` trials at random moments of training (every learner, local folders and s3
stores) and of analysis.

Not part of the quick suite (minutes). Kinds (``--kinds``, default all):

- ``swingup``: a small sweep with ``volatility train swingup ... --workers 2``; at a random moment
  either one dask worker process is killed (dask restarts it and retries its task; the sweep must
  finish by itself) or the whole process tree (then ``--resume``). Reference: a straight serial
  sweep of the same groups (``--seeds-per-group 2``). Then the analysis trials: ``volatility
  analyze RUNS --out OUT --workers 2`` killed (the whole tree) at a random moment; ``OUT`` must
  then be absent or a complete analysis identical to the reference, and a rerun must give the
  reference's volatility.nc.
- ``pixels`` (``swingup-pixels``, the crowd DQN) and ``ddpg`` (on ``Pendulum-v1``): tiny runs,
  serially and with ``--workers 2``; the process group is killed, then ``--resume``. Reference:
  a straight run of the same command.
- ``s3``: the same commands with ``--out s3://soak/trial-K`` against a moto S3 server on
  127.0.0.1 (``AWS_ENDPOINT_URL``; every trial with its own staging cache, ``XDG_CACHE_HOME``);
  the remote copy is checked after the kill, resumed either from the same staging copy or from
  a fresh one (another machine: the remote copy is pulled), checked again, downloaded and
  compared with the straight local reference.

Kill moments are drawn with ``random.Random(--seed)`` over the whole run, from the timeline of
the kind's straight run (watched through its run.json files): ``early`` (before the first
flush), ``middle`` (between the first flush and the end) or ``final`` (right after the R-th
run.json says complete, R drawn: during the final status writes and, for s3, the last pushes).
After every kill: ``volatility check`` (corrupt: it says damaged, exit 1), ``--resume`` to
completion (unresumable: the resume fails or the runs are not all complete after it), ``check``
again, and every array and record compared bit for bit with the reference
(``same_bits.compare_runs``). A failed trial is rerun once with the same kill moment to see
whether the failure is stable. Goal: 0 everywhere.

    python benchmarks/soak.py [--kinds swingup,pixels,ddpg,s3] [--trials 10]
                              [--analysis-trials 5] [--seed 0]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import random
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from fuzz_s3 import s3_server  # noqa: E402  (the moto server the tests use)
from same_bits import compare_analyses, compare_runs  # noqa: E402

RESULTS = Path(__file__).parent / "results" / "soak.json"
SWEEP = ["train", "swingup", "--ensemble-size", "1", "3", "--seeds", "0-3", "--steps", "2000",
         "--steps-per-episode", "200", "--scg-iterations", "2", "--flush-every", "1",
         "--threads", "1", "--no-progress"]
PIXELS = ["train", "swingup-pixels", "--ensemble-size", "2", "--seeds", "0-1", "--steps", "160",
          "--steps-per-episode", "40", "--batch-size", "8", "--adam-steps", "2",
          "--replays-per-episode", "1", "--checkpoint-every", "3", "--evaluation-every", "2",
          "--flush-every", "1", "--threads", "1", "--no-progress"]
DDPG = ["train", "ddpg", "--preset", "paper", "--env", "Pendulum-v1", "--ensemble-size", "2",
        "--seeds", "0-1",
        "--steps", "1000", "--warmup-steps", "200", "--probe-size", "8",
        "--updates-per-episode", "5", "--batch-size", "8", "--checkpoint-every", "3",
        "--evaluation-every", "2", "--evaluation-steps", "30", "--flush-every", "1",
        "--threads", "1", "--no-progress"]
WORKERS = ["--workers", "2"]
VARIANTS = {  # (kind, variant): (the command, the extra options of its straight reference)
    ("swingup", "workers"): ([*SWEEP, *WORKERS], ["--seeds-per-group", "2"]),
    ("pixels", "serial"): (PIXELS, []),
    ("pixels", "workers"): ([*PIXELS, *WORKERS], []),
    ("ddpg", "serial"): (DDPG, []),
    ("ddpg", "workers"): ([*DDPG, *WORKERS], []),
}
S3_VARIANTS = [("ddpg", "serial"), ("pixels", "serial"), ("swingup", "workers"),
               ("ddpg", "workers"), ("pixels", "workers")]
RUNS = {"swingup": 8, "pixels": 2, "ddpg": 2}
PHASES = ("early", "middle", "final")
BUCKET = "soak"
POLL = 0.01
COUNT = re.compile(r"(\d+) runs?: (\d+) complete, (\d+) resumable, (\d+) damaged, "
                   r"(\d+) unreadable")


def volatility(*args: str, env: dict | None = None,
               timeout: float = 900) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "volatility", *args], capture_output=True,
                          text=True, timeout=timeout, env=env)


def start(*args: str, env: dict | None = None) -> subprocess.Popen:
    """``volatility ARGS`` in a process group of its own (so the whole tree can be killed)."""
    return subprocess.Popen([sys.executable, "-m", "volatility", *args],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            start_new_session=True, env=env)


def descendants(pid: int) -> list[int]:
    """Every process below ``pid`` (from /proc)."""
    children: dict[int, list[int]] = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        children.setdefault(int(fields[1]), []).append(int(entry.name))
    out, todo = [], [pid]
    while todo:
        for child in children.get(todo.pop(), []):
            out.append(child)
            todo.append(child)
    return out


def worker_processes(pid: int) -> list[int]:
    """The dask worker processes of the sweep ``pid`` (spawned by the nannies)."""
    found = []
    for child in descendants(pid):
        try:
            cmdline = Path(f"/proc/{child}/cmdline").read_bytes().replace(b"\0", b" ")
        except OSError:
            continue
        if b"multiprocessing" in cmdline and b"resource_tracker" not in cmdline:
            found.append(child)
    return found


def kill_tree(proc: subprocess.Popen) -> int:
    """SIGKILL the process group of ``proc`` and every process below it; how many."""
    pids = [proc.pid, *descendants(proc.pid)]
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass
    for pid in pids[1:]:  # any that left the group
        try:
            os.kill(pid, signal.SIGKILL)
        except (ProcessLookupError, PermissionError):
            pass
    return len(pids)


def run_states(pattern: tuple[Path, str]) -> list[dict]:
    """(flushes, status) of every run.json matching ``pattern`` (folder, glob) now."""
    folder, glob = pattern
    states = []
    for path in folder.glob(glob):
        try:
            meta = json.loads(path.read_text())
            states.append({"flushes": int(meta["counts"]["flushes"]), "status": meta["status"]})
        except (OSError, ValueError, KeyError, TypeError):
            continue
    return states


def watch(args: list[str], watched: tuple[Path, str], plan: dict | None = None, *,
          env: dict | None = None) -> dict:
    """Run ``volatility ARGS``, watching its run.json files; kill it as ``plan`` says (None:
    let it finish). Returns its exit, length, timeline (first flush, first complete) and what
    the runs were at the kill."""
    proc = start(*args, env=env)
    t0 = time.monotonic()
    timeline: dict = {"first_flush": None, "first_complete": None}
    killed, at, seen, trigger = 0, None, {"flushes": 0, "complete": 0}, None
    while proc.poll() is None:
        now = time.monotonic() - t0
        states = run_states(watched)
        flushes = max((s["flushes"] for s in states), default=0)
        complete = sum(s["status"] == "complete" for s in states)
        if flushes >= 1 and timeline["first_flush"] is None:
            timeline["first_flush"] = now
        if complete and timeline["first_complete"] is None:
            timeline["first_complete"] = now
        if plan is not None and not killed:
            if plan["phase"] == "final":
                if trigger is None and complete >= plan["complete"]:
                    trigger = now
                due = trigger is not None and now >= trigger + plan["delay_s"]
            else:
                due = now >= plan["at_s"]
            if due:
                at, seen = now, {"flushes": flushes, "complete": complete}
                if plan.get("action") == "worker":
                    workers = worker_processes(proc.pid)
                    if workers:
                        os.kill(random.Random(plan["victim"]).choice(workers), signal.SIGKILL)
                        killed = 1
                    else:
                        killed = -1  # none found: nothing killed
                else:
                    killed = kill_tree(proc)
        time.sleep(POLL)
    try:
        _, err = proc.communicate(timeout=900)
    except subprocess.TimeoutExpired:
        kill_tree(proc)
        _, err = proc.communicate()
    return {"exit": proc.returncode, "length": time.monotonic() - t0, "timeline": timeline,
            "killed": max(killed, 0), "at_s": None if at is None else round(at, 3),
            "runs_at_kill": seen, "stderr": (err or "").strip().splitlines()[-3:]}


def draw_plan(rng: random.Random, timeline: dict, length: float, runs: int,
              action: str = "tree") -> dict:
    """A kill moment: early, middle (by time, from the straight run's timeline) or final (after
    the R-th complete status, plus up to 50 ms)."""
    phase = rng.choice(PHASES)
    first = timeline["first_flush"] or 0.5 * length
    plan = {"phase": phase, "action": action, "victim": rng.randrange(1 << 30)}
    if phase == "early":
        plan["at_s"] = round(rng.uniform(0.0, first), 3)
    elif phase == "middle":
        plan["at_s"] = round(rng.uniform(first, length), 3)
    else:
        plan["complete"] = rng.randint(1, runs)
        plan["delay_s"] = round(rng.uniform(0.0, 0.05), 3)
    return plan


def check(target: str, env: dict | None = None) -> dict:
    """``volatility check TARGET``: exit, the counts line, damaged/unreadable lines."""
    done = volatility("check", target, "--no-progress", env=env)
    text = done.stdout + done.stderr
    found = COUNT.search(text)
    counts = dict(zip(("runs", "complete", "resumable", "damaged", "unreadable"),
                      map(int, found.groups()))) if found else None
    bad = [line.strip() for line in text.splitlines()
           if "damaged" in line and not COUNT.search(line) or "unreadable" in line
           and not COUNT.search(line)]
    return {"exit": done.returncode, "counts": counts, "lines": bad[:5],
            "said": text.strip().splitlines()[-1:] if done.returncode else []}


def s3_env(root: Path, staging: str) -> dict:
    return {**os.environ, "XDG_CACHE_HOME": str(root / f"cache-{staging}")}


def pull(prefix: str, local: Path) -> None:
    """Download every object below ``s3://BUCKET/prefix`` (but the locks) into ``local``."""
    import s3fs

    fs = s3fs.S3FileSystem(use_listings_cache=False)
    root = f"{BUCKET}/{prefix}"
    keys = [k for k in fs.find(root) if not k.endswith("/.lock")]
    for key, data in (fs.cat(keys).items() if keys else []):
        path = local / key[len(root) + 1:]
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(data)


def kill_trial(root: Path, name: str, command: list[str], reference: Path, plan: dict,
               *, s3: bool = False, staging: str = "same") -> dict:
    """One kill -> check -> resume -> check -> compare trial of ``command`` (local, or into
    s3://BUCKET/NAME with its own staging cache, resumed from the ``same`` or a ``fresh``
    one)."""
    out = f"s3://{BUCKET}/{name}" if s3 else str(root / name)
    env = s3_env(root, f"{name}-a") if s3 else None
    watched = (root / f"cache-{name}-a" / "crowd-volatility" / "remote", "*/*/run.json") \
        if s3 else (root / name, "*/run.json")
    killed = watch([*command, "--out", out], watched, plan, env=env)
    record = {"trial": name, **plan, **{k: killed[k] for k in ("exit", "at_s", "killed",
                                                                 "runs_at_kill")}}
    after_kill = check(out, env)
    resume_env = env if not s3 or staging == "same" else s3_env(root, f"{name}-b")
    resumed = volatility(*command, "--out", out, "--resume", env=resume_env)
    after = check(out, resume_env)
    local = root / f"{name}-pulled" if s3 else Path(out)
    if s3:
        pull(name, local)
    compared, problems = compare_runs(reference, local) if local.exists() else (0, ["no runs"])
    complete = after["counts"] is not None and after["counts"]["complete"] == \
        after["counts"]["runs"]
    record.update({
        "staging": staging if s3 else None,
        "check_after_kill": after_kill,
        "corrupt": bool(after_kill["counts"] and after_kill["counts"]["damaged"])
        or after_kill["exit"] == 1 or after["exit"] == 1,
        "unresumable": resumed.returncode != 0 or not complete,
        "resume_exit": resumed.returncode,
        "resume_said": resumed.stderr.strip().splitlines()[-2:] if resumed.returncode else [],
        "check_after_resume": after, "compared": compared, "differ": len(problems),
        "problems": problems[:5]})
    shutil.rmtree(local, ignore_errors=True)
    if not s3:
        shutil.rmtree(root / name, ignore_errors=True)
    return record


def details(record: dict) -> dict:
    """What a failed trial's checks and resume said."""
    keys = ("check_after_kill", "resume_said", "resume_error", "error", "check_after_resume",
            "problems", "staging")
    return {k: record[k] for k in keys if record.get(k)}


def failed(record: dict) -> bool:
    return record["corrupt"] or record["unresumable"] or record["differ"] > 0


class Blocked(Exception):
    """A kind's straight reference run failed: its trials cannot run."""


class References:
    """Straight local runs of each variant, trained once when first needed, and their
    timelines."""

    def __init__(self, root: Path):
        self.root, self.made, self.made_s3 = root, {}, {}

    def get(self, kind: str, variant: str) -> tuple[Path, dict]:
        if isinstance(self.made.get((kind, variant)), Blocked):
            raise self.made[(kind, variant)]
        if (kind, variant) not in self.made:
            command, extra = VARIANTS[(kind, variant)]
            folder = self.root / f"reference-{kind}-{variant}"
            straight = [*command[:-len(WORKERS)], *extra] if extra else command
            done = watch([*straight, "--out", str(folder)], (folder, "*/run.json"))
            if done["exit"] != 0:
                self.made[(kind, variant)] = Blocked(
                    f"the straight run failed (exit {done['exit']}): volatility "
                    f"{' '.join(straight)} --out DIR: {' | '.join(done['stderr'])}")
                raise self.made[(kind, variant)]
            if extra:  # the timeline of the distributed command itself
                timing = self.root / "timing"
                done = watch([*command, "--out", str(timing)], (timing, "*/run.json"))
                shutil.rmtree(timing, ignore_errors=True)
            self.made[(kind, variant)] = (folder, done)
        return self.made[(kind, variant)]


def run_kind(kind: str, args, rng: random.Random, root: Path, refs: References) -> dict:
    """Every trial of one kind (the s3 kind cycles through S3_VARIANTS): per-variant summaries
    and the trials."""
    t0 = time.perf_counter()
    trials = []
    if kind == "s3":
        order = S3_VARIANTS[:]
        rng.shuffle(order)  # a blocked learner's trials go to the next one
        plans = [(order[k % len(order)], k) for k in range(args.trials * len(order))]
    else:
        plans = [((kind, variant), k) for (name, variant) in VARIANTS if name == kind
                 for k in range(args.trials)]
    blocked = {}
    for (learner, variant), k in plans:
        if len(trials) == args.trials:
            break
        try:
            reference, straight = refs.get(learner, variant)
        except Blocked as error:
            blocked[f"{learner}-{variant}"] = str(error)
            print(f"{kind} {learner} {variant} {k}: blocked: {error}", flush=True)
            continue
        command = VARIANTS[(learner, variant)][0]
        timeline, length = straight["timeline"], straight["length"]
        if kind == "s3" and (learner, variant) not in refs.made_s3:
            timed = watch([*command, "--out", f"s3://{BUCKET}/straight-{learner}-{variant}"],
                          (root / "cache-straight" / "crowd-volatility" / "remote",
                           "*/*/run.json"), env=s3_env(root, "straight"))
            pulled = root / "straight-pulled"
            pull(f"straight-{learner}-{variant}", pulled)
            _, problems = compare_runs(reference, pulled)
            shutil.rmtree(pulled, ignore_errors=True)
            shutil.rmtree(root / "cache-straight", ignore_errors=True)
            refs.made_s3[(learner, variant)] = (timed, problems)
        if kind == "s3":
            timed, straight_problems = refs.made_s3[(learner, variant)]
            timeline, length = timed["timeline"], timed["length"]
        plan = draw_plan(rng, timeline, length, RUNS[learner])
        staging = rng.choice(["same", "fresh"]) if kind == "s3" else None
        name = f"{kind}-{learner}-{variant}-{k}"
        record = kill_trial(root, name, command, reference, plan, s3=kind == "s3",
                            staging=staging or "same")
        record.update(learner=learner, variant=variant)
        if failed(record):  # the same kill moment once more: is it stable?
            print(f"{name} FAILED: {json.dumps(details(record))}", flush=True)
            again = kill_trial(root, name + "-rerun", command, reference, plan,
                               s3=kind == "s3", staging=staging or "same")
            record["rerun"] = again
            record["stable"] = failed(again)
        trials.append(record)
        print(f"{name}: kill {plan['phase']} at {record['at_s']} s (runs then "
              f"{record['runs_at_kill']}): corrupt {record['corrupt']}, unresumable "
              f"{record['unresumable']}, {record['differ']} of {record['compared']} differ"
              + (f"; rerun fails again: {record['stable']}" if "rerun" in record else ""),
              flush=True)
    summary = {"trials": len(trials), "corrupt": sum(t["corrupt"] for t in trials),
               "unresumable": sum(t["unresumable"] for t in trials),
               "differ": sum(t["differ"] > 0 for t in trials),
               "failed_again_on_rerun": sum(bool(t.get("stable")) for t in trials),
               "phases": {p: sum(t["phase"] == p for t in trials) for p in PHASES},
               "seconds": round(time.perf_counter() - t0, 1)}
    if blocked:
        summary["blocked"] = blocked
    if kind == "s3":
        summary["straight_s3_differs_from_local"] = {
            f"{a}-{b}": len(p) for (a, b), (_, p) in refs.made_s3.items()}
    return {"summary": summary, "trials": trials}


def swingup_plan(straight: dict, rng: random.Random) -> dict:
    """Kill one worker (by time) or the whole tree (any phase)."""
    mode = rng.choice(["worker", "all"])
    if mode == "worker":
        return {"mode": mode, "phase": "middle", "action": "worker",
                "victim": rng.randrange(1 << 30),
                "at_s": round(rng.uniform(0.15, 0.95) * straight["length"], 3)}
    return {"mode": mode, **draw_plan(rng, straight["timeline"], straight["length"],
                                      RUNS["swingup"])}


def swingup_trial(root: Path, reference: Path, plan: dict, k: int | str) -> dict:
    """One sweep trial, killed as ``plan`` says."""
    mode = plan["mode"]
    out = root / f"train-{k}"
    command = VARIANTS[("swingup", "workers")][0]
    killed = watch([*command, "--out", str(out)], (out, "*/run.json"), plan)
    record = {"trial": k, **plan, "at_s": killed["at_s"],
              "killed": killed["killed"], "exit": killed["exit"],
              "runs_at_kill": killed["runs_at_kill"]}
    unresumable = False
    if mode == "worker" and killed["exit"] != 0:
        unresumable = True
        record["error"] = killed["stderr"][-1:]
    after_kill = check(str(out)) if out.exists() else None
    corrupt_before = bool(after_kill and after_kill["exit"] == 1)
    if mode == "all" or killed["exit"] != 0:
        resumed = volatility(*command, "--out", str(out), "--resume")
        if resumed.returncode != 0:
            unresumable = True
            record["resume_error"] = resumed.stderr.strip().splitlines()[-1:]
    after = check(str(out))
    if after["counts"] is None or after["counts"]["complete"] != after["counts"]["runs"]:
        unresumable = True
    compared, problems = compare_runs(reference, out) if out.exists() else (0, ["no runs"])
    record.update({"check_after_kill": after_kill, "corrupt_after_kill": corrupt_before,
                   "corrupt": after["exit"] == 1 or corrupt_before,
                   "unresumable": unresumable, "compared": compared,
                   "differ": len(problems), "problems": problems[:5]})
    shutil.rmtree(out, ignore_errors=True)
    return record


def analysis_trial(root: Path, runs: Path, reference_nc: Path, length: float,
                   rng: random.Random, k: int) -> dict:
    out = root / f"analysis-{k}"
    at = rng.uniform(0.1, 1.0) * length
    proc = start("analyze", str(runs), "--out", str(out), "--window", "all", "--workers", "2",
                 "--no-progress")
    time.sleep(at)
    if proc.poll() is None:
        kill_tree(proc)
    proc.communicate()
    record = {"trial": k, "at_s": round(at, 2), "exit": proc.returncode}
    half_written = False
    if out.exists() and (out / "volatility.nc").exists():
        compared, problems = compare_analyses(reference_nc, out / "volatility.nc")
        half_written = bool(problems)
    elif out.exists() and any(out.iterdir()):
        half_written = True  # a folder with outputs but without volatility.nc
    rerun = volatility("analyze", str(runs), "--out", str(out), "--window", "all",
                       "--workers", "2", "--no-progress")
    compared, problems = (compare_analyses(reference_nc, out / "volatility.nc")
                          if rerun.returncode == 0 else (0, ["rerun failed: "
                                                            + rerun.stderr.strip()[-200:]]))
    record.update({"half_written": half_written, "rerun_differs": bool(problems),
                   "problems": problems[:5]})
    shutil.rmtree(out, ignore_errors=True)
    return record


def run_swingup(args, rng: random.Random, root: Path, refs: References) -> tuple[dict, dict]:
    """The sweep and analysis trials: (the summary and trials under the original keys, the
    per-kind entry)."""
    t0 = time.perf_counter()
    reference, straight = refs.get("swingup", "workers")
    print(f"a straight sweep on 2 workers takes {straight['length']:.1f} s (first flush "
          f"{straight['timeline']['first_flush']}, first complete "
          f"{straight['timeline']['first_complete']}); kill moments drawn in it", flush=True)
    trials = []
    for k in range(args.trials):
        plan = swingup_plan(straight, rng)
        t = swingup_trial(root, reference, plan, k)
        if failed(t):  # the same kill moment once more: is it stable?
            print(f"train {k} FAILED: {json.dumps(details(t))}", flush=True)
            t["rerun"] = swingup_trial(root, reference, plan, f"{k}-rerun")
            t["stable"] = failed(t["rerun"])
        trials.append(t)
        print(f"train {k}: kill {t['mode']} ({t['phase']}) at {t['at_s']} s (runs then "
              f"{t['runs_at_kill']}): corrupt {t['corrupt']}, unresumable {t['unresumable']}, "
              f"{t['differ']} of {t['compared']} differ"
              + (f"; rerun fails again: {t['stable']}" if "rerun" in t else ""), flush=True)
    reference_out = root / "reference-analysis"
    analyses = []
    if args.analysis_trials:
        t1 = time.perf_counter()
        done = volatility("analyze", str(reference), "--out", str(reference_out), "--window",
                          "all", "--workers", "2", "--no-progress")
        if done.returncode != 0:
            raise SystemExit(f"the reference analysis failed: {done.stderr.strip()}")
        a_length = time.perf_counter() - t1
    for k in range(args.analysis_trials):
        analyses.append(analysis_trial(root, reference, reference_out / "volatility.nc",
                                       a_length, rng, k))
        a = analyses[-1]
        print(f"analyze {k}: kill at {a['at_s']} s: half-written {a['half_written']}, "
              f"rerun differs {a['rerun_differs']}", flush=True)
    summary = {
        "training_trials": len(trials),
        "corrupt_stores": sum(t["corrupt"] for t in trials),
        "unresumable": sum(t["unresumable"] for t in trials),
        "resumed_runs_differ": sum(t["differ"] > 0 for t in trials),
        "analysis_trials": len(analyses),
        "half_written_outputs": sum(a["half_written"] for a in analyses),
        "analysis_reruns_differ": sum(a["rerun_differs"] for a in analyses),
    }
    kind = {"summary": {"trials": len(trials), "corrupt": summary["corrupt_stores"],
                        "unresumable": summary["unresumable"],
                        "differ": summary["resumed_runs_differ"],
                        "failed_again_on_rerun": sum(bool(t.get("stable")) for t in trials),
                        "phases": {p: sum(t["phase"] == p for t in trials) for p in PHASES},
                        "seconds": round(time.perf_counter() - t0, 1)},
            "trials": trials}
    return {"summary": summary, "trials": trials, "analyses": analyses}, kind


def table(kinds: dict) -> list[str]:
    lines = ["| kind | variant | trials | corrupt (check exit 1) | unresumable | "
             "differ from straight | failed again on rerun | phases e/m/f | seconds |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for kind, entry in kinds.items():
        if "summary" not in entry:
            lines.append(f"| {kind} | blocked: the straight run failed | | | | | | | |")
            continue
        groups: dict = {}
        for t in entry["trials"]:
            label = f"{t.get('learner', 'swingup')} {t.get('variant', 'workers')}"
            groups.setdefault(label, []).append(t)
        for label, ts in groups.items():
            phases = "/".join(str(sum(t["phase"] == p for t in ts)) for p in PHASES)
            lines.append(f"| {kind} | {label} | {len(ts)} | {sum(t['corrupt'] for t in ts)} | "
                         f"{sum(t['unresumable'] for t in ts)} | "
                         f"{sum(t['differ'] > 0 for t in ts)} | "
                         f"{sum(bool(t.get('stable')) for t in ts)} | {phases} | |")
        s = entry["summary"]
        lines.append(f"| **{kind}** | all | {s['trials']} | {s['corrupt']} | "
                     f"{s['unresumable']} | {s['differ']} | "
                     f"{s['failed_again_on_rerun']} | "
                     f"{'/'.join(str(s['phases'][p]) for p in PHASES)} | {s['seconds']} |")
    return lines


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--kinds", default="swingup,pixels,ddpg,s3",
                        help="comma-separated: swingup, pixels, ddpg, s3 (default all)")
    parser.add_argument("--trials", type=int, default=10,
                        help="kill trials per kind (per variant: serial, --workers 2)")
    parser.add_argument("--analysis-trials", type=int, default=5,
                        help="analysis kill trials (with the swingup kind)")
    parser.add_argument("--seed", type=int, default=0, help="the kill moments' random seed")
    parser.add_argument("--json", type=Path, default=RESULTS)
    args = parser.parse_args()
    kinds = [k.strip() for k in args.kinds.split(",") if k.strip()]
    unknown = sorted(set(kinds) - {"swingup", "pixels", "ddpg", "s3"})
    if unknown or not kinds:
        parser.error(f"--kinds: unknown kind {unknown[0] if unknown else '(none)'}; choose "
                     "from swingup, pixels, ddpg, s3")
    rng = random.Random(args.seed)
    root = Path(tempfile.mkdtemp(prefix="soak-"))
    refs = References(root)
    results: dict = {"seed": args.seed, "trials_per_kind": args.trials, "kinds": {}}
    servers = contextlib.ExitStack()
    try:
        for kind in kinds:
            print(f"== {kind}", flush=True)
            if kind == "swingup":
                try:
                    original, entry = run_swingup(args, rng, root, refs)
                except Blocked as error:
                    print(f"swingup: blocked: {error}", flush=True)
                    results["kinds"][kind] = {"blocked": str(error)}
                    continue
                results.update(original)
            else:
                if kind == "s3":
                    servers.enter_context(s3_server(root, BUCKET))
                entry = run_kind(kind, args, rng, root, refs)
            results["kinds"][kind] = entry
            print(f"{kind}: {entry['summary']}", flush=True)
    finally:
        servers.close()
        shutil.rmtree(root, ignore_errors=True)
    lines = table(results["kinds"])
    print("\n".join(lines))
    if "summary" in results:
        s = results["summary"]
        print(f"analysis trials {s['analysis_trials']}: half-written outputs "
              f"{s['half_written_outputs']}, reruns differing {s['analysis_reruns_differ']}")
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(results, indent=1))
    print(f"wrote {args.json}")
    bad = sum(e["summary"]["corrupt"] + e["summary"]["unresumable"] + e["summary"]["differ"]
              + len(e["summary"].get("blocked", ())) if "summary" in e else 1
              for e in results["kinds"].values())
    if "summary" in results:
        bad += results["summary"]["half_written_outputs"] \
            + results["summary"]["analysis_reruns_differ"]
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
