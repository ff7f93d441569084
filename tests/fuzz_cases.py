"""Damaged copies of real runs and the contract every reader keeps on them: the generator
library of the fuzz/property harness (tests/test_fuzz_runs.py runs a bounded version in CI,
benchmarks/fuzz_runs.py a long one).

One pristine tiny run per kind (:func:`train_pristine`: a swing-up crowd, a pixel crowd, DDPG on
Pendulum-v1, SB3 DQN and TD3 recordings, and an s3 store, the swing-up run uploaded to a moto
server) is copied, damaged by one :class:`Mutation` drawn from :func:`class_strategies` (one
hypothesis strategy per fault class), and the ``volatility`` commands are run in-process on the
copy by :func:`run_case`, which returns the contract's failures:

* exit 0 with a correct result, or exit 1 (check only) / 2 with exactly one line on stderr and no
  traceback; never an exception out of ``main()``; no raw control character but ``\\n`` printed;
* nothing below the case folder changed but the given ``--out`` (every file hashed before and
  after each command), except by ``train --resume`` of a run that ``check`` calls complete;
* the ``evilmod`` module a hostile ``task.env_id`` names (importable, it writes a marker file when
  imported) is never imported;
* ``check`` and the readers agree: a run check calls complete is analysed and resumed, one it
  calls damaged or unreadable is refused by both, and a fault check must see (a deleted chunk, a
  store outside the folder, ...) makes it say so.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import os
import re
import shutil
import signal
import sys
import traceback
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import fuzz_s3
from fuzz_s3 import s3_server  # noqa: F401  (re-exported: one module for the harness)
from hypothesis import strategies as st

KINDS = ("swingup", "pixels", "ddpg", "sb3", "s3")
COMMAND_TIMEOUT = 120
"""Seconds one command may take before the case counts as hung (a failure of its own)."""

_TRAIN = {
    "swingup": (["train", "swingup", "--ensemble-size", "2", "--seeds", "0",
                 "--steps-per-episode", "200", "--scg-iterations", "2"], 400, 600),
    "pixels": (["train", "swingup-pixels", "--ensemble-size", "2", "--seeds", "0",
                "--steps-per-episode", "40", "--batch-size", "4", "--adam-steps", "1",
                "--replays-per-episode", "1", "--checkpoint-every", "2"], 80, 120),
    "ddpg": (["train", "ddpg", "--preset", "paper", "--env", "Pendulum-v1", "--ensemble-size", "2",
              "--seeds", "0", "--warmup-steps", "200", "--probe-size", "8", "--updates-per-episode",
              "3", "--batch-size", "8", "--evaluation-every", "1", "--evaluation-steps",
              "30"], 400, 600),
}
_QUIET = ["--no-progress", "--threads", "1"]


@dataclass
class Pristine:
    """One undamaged run: ``root`` holds its folder ``name``; ``train`` the command line that
    trained it (``None``: not trained by ``volatility train``), ``steps`` and ``more`` its steps
    and an extension's."""

    kind: str
    root: Path
    name: str
    grid: str
    train: list[str] | None = None
    steps: int = 0
    more: int = 0
    files: list[str] = field(default_factory=list)
    meta: dict = field(default_factory=dict)

    def resume(self, out: Path, extend: bool) -> list[str]:
        steps = self.more if extend else self.steps
        return [*self.train, "--steps", str(steps), "--out", str(out), *_QUIET, "--resume"]


def _info(kind: str, root: Path, train=None, steps=0, more=0) -> Pristine:
    (run,) = [p for p in root.iterdir() if (p / "run.json").is_file()]
    meta = json.loads((run / "run.json").read_text())
    grid = ",".join(f"{k}={v[0]!r}:{v[1]!r}:5" for k, v in meta["task"]["grid"].items())
    files = sorted(str(p.relative_to(run)) for p in run.rglob("*") if p.is_file())
    return Pristine(kind, root, run.name, grid, train, steps, more, files, meta)


def train_pristine(kind: str, where: Path) -> list[Pristine]:
    """Train the tiny pristine run(s) of ``kind`` below ``where`` (two for sb3: DQN, TD3)."""
    import torch

    from volatility.cli.main import main

    torch.set_num_threads(1)
    where = where.resolve()
    if kind in _TRAIN:
        argv, steps, more = _TRAIN[kind]
        root = where / kind
        with contextlib.redirect_stdout(io.StringIO()):
            code = main([*argv, "--steps", str(steps), "--out", str(root), *_QUIET])
        assert code == 0, f"training the pristine {kind} run failed"
        return [_info(kind, root, argv, steps, more)]
    if kind == "s3":  # the swing-up run, uploaded per case
        return as_s3(train_pristine("swingup", where / "s3"))
    import stable_baselines3 as sb3

    from agents.sb3 import RecordRun

    torch.manual_seed(0)
    dqn = sb3.DQN("MlpPolicy", "CartPole-v1", seed=0, learning_starts=100, learning_rate=2e-3,
                  train_freq=4, target_update_interval=100, policy_kwargs={"net_arch": [16]})
    dqn.learn(400, callback=RecordRun(where / "sb3-dqn", evaluation_every=200, flush_every=200))
    td3 = sb3.TD3("MlpPolicy", "Pendulum-v1", seed=0, learning_starts=100,
                  policy_kwargs={"net_arch": [16, 16]})
    td3.learn(250, callback=RecordRun(where / "sb3-td3", weights="probe", checkpoint_every=40,
                                      probe_size=20, evaluation_every=150, flush_every=120))
    return [_info(kind, where / "sb3-dqn"), _info(kind, where / "sb3-td3")]


def as_s3(swingup: list[Pristine]) -> list[Pristine]:
    """The s3 kind's pristine runs: the swing-up ones, uploaded by each case (read only)."""
    return [_info("s3", p.root) for p in swingup]


@contextlib.contextmanager
def small_figures(dpi: int = 12):
    """Figures drawn in full but saved at ``dpi``: most of an accepted analyze's time is PNG
    drawing, the same code at any resolution."""
    import volatility.report.analysis as analysis
    import volatility.report.figures as figures

    saved = {m: m.DPI for m in (analysis, figures) if hasattr(m, "DPI")}
    for module in saved:
        module.DPI = dpi
    try:
        yield
    finally:
        for module, old in saved.items():
            module.DPI = old


# --- mutations ---------------------------------------------------------------------------


@dataclass(frozen=True)
class Mutation:
    """One fault: its class, the file (or run.json key path) it hits, its arguments, and
    ``damaged``: whether ``check`` must call the run damaged or unreadable."""

    cls: str
    target: str
    args: tuple = ()
    damaged: bool = False

    def __str__(self) -> str:
        args = ", ".join(repr(a)[:60] for a in self.args)
        return f"{self.cls}({self.target!r}{', ' if args else ''}{args})"


RAW_VALUES = ("NaN", "Infinity", "-Infinity", "1e400", "-1", "0", "1000000000000000",
              "-1000000000000000", "18446744073709551616", "null", "true", '""', "[]", "{}",
              '"\\u001b[31mred\\u001b[0m"', '"\\u202eevil"', '"a\\u0000b"', '"\\r\\x"',
              '"../../outside"', '"/etc/passwd"', "[" * 5000 + "]" * 5000,
              '{"a":' * 3000 + "1" + "}" * 3000, '"' + "x" * 100000 + '"')
"""run.json values as raw JSON text: non-standard numbers, huge and negative integers, wrong
types, control characters, deep nesting (broken strings like ``"\\r\\x"`` on purpose)."""

HOSTILE_STORES = ("../x", "/etc", "..", ".", "../../outside/copy.zarr", "<outside>/copy.zarr",
                  "checkpoints.zarr/../../outside/copy.zarr", "~/x.zarr", "a\x1b[2Jb.zarr", "")
"""``stores`` keys out of the folder (``<outside>`` is the case's folder beside the runs, which
holds a valid copy of the store, so a reader that follows the key finds good data)."""

ENV_IDS = ("evilmod:Evil", "evilmod:Evil-v0", "os:system", "NoSuchEnv-v9", "../evilmod",
           "\x1b[2Jevil", "")


def key_paths(meta, prefix=(), depth=0) -> list[tuple]:
    """Every key path of a run.json (dict keys and list indices), to four levels deep."""
    out = []
    items = meta.items() if isinstance(meta, dict) else enumerate(meta) \
        if isinstance(meta, list) else ()
    for key, value in items:
        out.append((*prefix, key))
        if depth < 3:
            out += key_paths(value, (*prefix, key), depth + 1)
    return out


def class_strategies(p: Pristine) -> dict[str, st.SearchStrategy[Mutation]]:
    """One strategy per fault class, for the files and run.json of ``p``."""
    chunks = [f for f in p.files if ".zarr/" in f and not f.endswith("zarr.json")]
    metas = [f for f in p.files if f.endswith("zarr.json")]
    records = [f for f in p.files if f.endswith(".jsonl")]
    paths = [json.dumps(k) for k in key_paths(p.meta)]
    stores = sorted(p.meta.get("stores") or {})
    counts = [f"counts.{k}" for k in p.meta.get("counts", {})] + ["complete_updates"]
    offset = st.floats(0, 1, exclude_max=True)
    spots = st.lists(st.tuples(offset, st.integers(1, 255)), min_size=1, max_size=8)
    junk = st.binary(max_size=64)
    name = st.sampled_from(["junk", "run.json.bak", ".hidden", "c\x1b[31m", "x\nnewline",
                            "\udcff\udcfe", "zarr.json.tmp", "99"])
    where = st.sampled_from(["", *{str(Path(f).parent) for f in chunks + metas}])
    size = p.meta.get("ensemble_size", 1)
    kinds = [k for k in ("mlp", "ddpg", "conv", "bogus", "") if
             k != p.meta.get("decision_model", {}).get("kind")]
    s = {
        "chunk-delete": st.builds(lambda f: Mutation("chunk-delete", f, (), True),
                                  st.sampled_from(chunks)),
        "chunk-truncate": st.builds(lambda f, x: Mutation("chunk-truncate", f, (x,), True),
                                    st.sampled_from(chunks), offset),
        "chunk-garble": st.builds(lambda f, x: Mutation("chunk-garble", f, tuple(x), True),
                                  st.sampled_from(chunks), spots),
        "meta-damage": st.builds(lambda f, how, x: Mutation("meta-damage", f, (how, x), True),
                                 st.sampled_from(metas),
                                 st.sampled_from(["delete", "truncate", "garble", "empty"]),
                                 offset),
        "records-truncate": st.builds(lambda f, x: Mutation("records-truncate", f, (x,), True),
                                      st.sampled_from(records), offset),
        "records-garble": st.builds(lambda f, x: Mutation("records-garble", f, tuple(x)),
                                    st.sampled_from(records), spots),
        "json-key-delete": st.builds(lambda k: Mutation("json-key-delete", k),
                                     st.sampled_from(paths)),
        "json-value": st.builds(lambda k, v: Mutation("json-value", k, (v,)),
                                st.sampled_from(paths),
                                st.one_of(st.sampled_from(RAW_VALUES),
                                          st.text(max_size=12).map(json.dumps),
                                          st.integers().map(str),
                                          st.floats(allow_nan=False,
                                                    allow_infinity=False).map(json.dumps),
                                          st.lists(st.integers(), max_size=3).map(json.dumps))),
        "json-stores": st.builds(lambda old, new: Mutation("json-stores", old, (new,), True),
                                 st.sampled_from(stores), st.sampled_from(HOSTILE_STORES)),
        "json-env": st.builds(lambda e: Mutation("json-env", '["task", "env_id"]', (e,)),
                              st.sampled_from(ENV_IDS)),
        "json-counts": st.one_of(
            st.builds(lambda k, how: Mutation("json-counts", k, (how,), k != "counts.flushes"),
                      st.sampled_from(counts), st.sampled_from(["+1", "*2", "1e15"])),
            st.builds(lambda k, how: Mutation("json-counts", k, (how,)),
                      st.sampled_from(counts), st.sampled_from(["-1", "0", "//2", "neg"]))),
        "json-status": st.builds(lambda v: Mutation("json-status", '["status"]', (v,)),
                                 st.sampled_from(["running", "failed", "diverged", "bogus", "",
                                                  None, 5, "complete\x1b[0m"])),
        "json-model": st.one_of(
            st.builds(lambda v: Mutation("json-model", '["ensemble_size"]', (v,),
                                         isinstance(v, int) and v != size),
                      st.sampled_from([0, -1, size + 1, max(size - 1, 0), 10**15, str(size)])),
            st.builds(lambda v: Mutation("json-model", '["decision_model", "kind"]', (v,), True),
                      st.sampled_from(kinds))),
        "json-bytes": st.builds(lambda how, x: Mutation("json-bytes", "run.json", (how, x),
                                                        how != "bom"),
                                st.sampled_from(["empty", "non-utf8", "truncate", "delete",
                                                 "nul", "bom"]), offset),
        "junk-files": st.builds(lambda w, n, b: Mutation("junk-files", w, (n, b)),
                                where, name, junk),
        "symlink-out": st.one_of(
            st.builds(lambda f: Mutation("symlink-out", f, ("garbage",), f != "run.json"),
                      st.sampled_from(p.files)),
            st.builds(lambda w: Mutation("symlink-out", w, ("dir",)), where)),
    }
    if p.kind == "s3":  # objects have no symlinks nor undecodable names
        del s["symlink-out"]
        s["junk-files"] = st.builds(lambda w, n, b: Mutation("junk-files", w, (n, b)), where,
                                    st.sampled_from(["junk", "run.json.bak", "99", "c\x1b[31m"]),
                                    junk)
    return s


def _garble(path: Path, spots) -> None:
    data = bytearray(path.read_bytes())
    for at, xor in spots:
        if data:
            data[int(at * len(data))] ^= xor
    path.write_bytes(bytes(data))


def _set(meta, keys, value=None, delete=False):
    for key in keys[:-1]:
        meta = meta[key]
    if delete:
        del meta[keys[-1]]
    else:
        meta[keys[-1]] = value


def _get(meta, keys):
    return _get(meta[keys[0]], keys[1:]) if keys else meta


_RAW = "\x00RAW\x00"


def _write_meta(path: Path, meta: dict, raw: str | None = None) -> None:
    text = json.dumps(meta, indent=1)
    if raw is not None:
        text = text.replace(json.dumps(_RAW), raw)
    path.write_text(text)


def apply(m: Mutation, run: Path, outside: Path) -> None:
    """Damage the run folder ``run`` by ``m``; ``outside`` is a folder beside the runs."""
    target = run / m.target
    meta_path = run / "run.json"
    if m.cls == "chunk-delete":
        target.unlink()
    elif m.cls in ("chunk-truncate", "records-truncate"):
        data = target.read_bytes()
        target.write_bytes(data[:int(m.args[0] * len(data))])
    elif m.cls in ("chunk-garble", "records-garble"):
        _garble(target, m.args)
    elif m.cls == "meta-damage":
        how, at = m.args
        data = target.read_bytes()
        if how == "delete":
            target.unlink()
        elif how == "empty":
            target.write_bytes(b"")
        elif how == "truncate":
            target.write_bytes(data[:int(at * len(data))])
        else:
            _garble(target, [(at, 0x5A), ((at + 0.37) % 1, 0xA5)])
    elif m.cls.startswith("json-") and m.cls != "json-bytes":
        meta = json.loads(meta_path.read_text())
        raw = None
        if m.cls == "json-key-delete":
            _set(meta, json.loads(m.target), delete=True)
        elif m.cls == "json-value":
            _set(meta, json.loads(m.target), _RAW)
            raw = m.args[0]
        elif m.cls == "json-stores":
            new = m.args[0].replace("<outside>", str(outside))
            shutil.copytree(run / m.target, outside / "copy.zarr", dirs_exist_ok=True)
            meta["stores"][new] = meta["stores"].pop(m.target)
        elif m.cls == "json-counts":
            keys = m.target.split(".")
            old = _get(meta, keys)
            how = m.args[0]
            new = {"+1": old + 1, "*2": old * 2 + 1, "1e15": 10**15, "-1": old - 1, "0": 0,
                   "//2": old // 2, "neg": -old - 1}[how]
            _set(meta, keys, new)
        else:  # json-env, json-status, json-model: one key set to a value
            _set(meta, json.loads(m.target), m.args[0])
        _write_meta(meta_path, meta, raw)
    elif m.cls == "json-bytes":
        how, at = m.args
        data = meta_path.read_bytes()
        cut = int(at * len(data))
        if how == "delete":
            meta_path.unlink()
        else:
            meta_path.write_bytes({"empty": b"", "truncate": data[:cut],
                                   "non-utf8": data[:cut] + b"\xff\xfe\xc3" + data[cut:],
                                   "nul": data[:cut] + b"\x00" + data[cut:],
                                   "bom": b"\xef\xbb\xbf" + data}[how])
    elif m.cls == "junk-files":
        folder = run / m.target
        name, data = m.args
        junk = folder / os.fsdecode(os.fsencode(name))
        if junk.exists():
            junk = folder / f"{name}.junk"
        junk.write_bytes(data)
    elif m.cls == "symlink-out":
        if m.args[0] == "garbage":
            (outside / "garbage").write_bytes(b"\x00garbage\xff" * 7)
            target.unlink()
            target.symlink_to(outside / "garbage")
        else:
            (target / "escape").symlink_to("/etc")
    else:
        raise ValueError(f"unknown mutation class {m.cls}")


# --- the contract ------------------------------------------------------------------------


class CommandTimeout(BaseException):
    pass


def _alarm(signum, frame):
    raise CommandTimeout()


@dataclass
class Outcome:
    argv: list[str]
    code: int | None
    out: str
    err: str
    error: str | None = None  # an exception out of main(): its last traceback lines
    warned: list[str] = field(default_factory=list)  # Python warnings it let through


def call(argv: list[str], cwd: Path, evil: Path) -> Outcome:
    """``volatility.cli.main.main(argv)`` in-process, in ``cwd``, with ``evil`` on sys.path."""
    from volatility.cli.main import main

    out, err = io.StringIO(), io.StringIO()
    here = os.getcwd()
    sys.path.insert(0, str(evil))
    old = signal.signal(signal.SIGALRM, _alarm)
    signal.alarm(COMMAND_TIMEOUT)
    code, error = None, None
    caught: list = []
    try:
        os.chdir(cwd)
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err), \
                warnings.catch_warnings(record=True) as caught:
            # what a user would see: the filters in force (the product's own among them), then
            # every other warning, each time
            warnings.simplefilter("always", append=True)
            code = main(argv)
    except SystemExit as stop:
        code = stop.code if isinstance(stop.code, int) else 2
    except CommandTimeout:
        error = f"hung for more than {COMMAND_TIMEOUT} s"
    except BaseException as exc:  # noqa: B036 (anything escaping main() breaks the contract)
        frames = traceback.extract_tb(exc.__traceback__)
        last = next((f for f in reversed(frames) if "site-packages" not in f.filename),
                    frames[-1])
        where = f"{Path(last.filename).name}:{last.lineno}"
        error = f"{type(exc).__name__} at {where}: {' '.join(str(exc).split())[:160]}"
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)
        os.chdir(here)
        sys.path.remove(str(evil))
        sys.modules.pop("evilmod", None)
    warned = [f"{w.category.__name__}: {w.message}" for w in caught]
    return Outcome(argv, code, out.getvalue(), err.getvalue(), error, warned)


def snapshot(root: Path, skip=()) -> dict[bytes, str]:
    """Every entry below ``root`` (bytes path -> file hash, link target or 'dir'), but the
    top-level folders named in ``skip``."""
    seen = {}
    base = os.fsencode(root)
    skips = {os.fsencode(s) for s in skip}
    for folder, dirs, files in os.walk(base):
        if folder == base:
            dirs[:] = [d for d in dirs if d not in skips]
        for name in dirs + files:
            full = os.path.join(folder, name)
            key = os.path.relpath(full, base)
            if os.path.islink(full):
                seen[key] = "link:" + os.fsdecode(os.readlink(full))
            elif os.path.isdir(full):
                seen[key] = "dir"
            else:
                with open(full, "rb") as f:
                    seen[key] = hashlib.sha1(f.read()).hexdigest()
    return seen


_CONTROL = re.compile(r"[\x00-\x09\x0b-\x1f\x7f-\x9f]")


def _changed(before: dict, after: dict) -> str:
    keys = sorted(k for k in before.keys() | after.keys() if before.get(k) != after.get(k))
    return ", ".join(os.fsdecode(k) for k in keys[:3]) + (" ..." if len(keys) > 3 else "")


def verdict(check: Outcome) -> str:
    """'complete', 'resumable', 'damaged', 'unreadable', 'refused' (exit 2) or 'broken'."""
    if check.error is not None or check.code not in (0, 1):
        return "refused" if check.code == 2 else "broken"
    counts = re.search(r"(\d+) complete, (\d+) resumable, (\d+) damaged, (\d+) unreadable",
                       check.out)
    if not counts:
        return "broken"
    for n, word in zip(counts.groups(), ("complete", "resumable", "damaged", "unreadable")):
        if int(n):
            return word
    return "refused"


def command_faults(o: Outcome, command: str) -> list[str]:
    """The contract's faults in one command's outcome (``command``: check, analyze, ...)."""
    if o.error is not None:
        return [f"exception: {o.error}"]
    faults = []
    if o.code not in (0, 1, 2) or (o.code == 1 and command != "check"):
        faults.append(f"exit status {o.code}")
    lines = o.err.splitlines()
    if "Traceback" in o.err:
        faults.append("traceback on stderr: " + (lines[-1] if lines else ""))
    if o.code == 2 and len(lines) != 1:
        faults.append(f"{len(lines)} lines on stderr: " + " | ".join(lines[-2:])[:200])
    if o.code == 1 and (len(lines) > 1 or not re.search(r"damaged|unreadable", o.out)):
        faults.append("exit 1 without a damaged/unreadable line")
    if o.code and o.warned:  # a refusal is its one line: no library warnings beside it
        faults.append(f"warning printed: {o.warned[0][:160]}")
    for stream, text in (("stdout", o.out), ("stderr", o.err)):
        bad = _CONTROL.search(text)
        if bad:
            faults.append(f"raw control character {bad.group()!r} on {stream}")
    return faults


@dataclass
class Case:
    """One damaged copy and its commands' outcomes; ``failures``: (command, fault) pairs."""

    kind: str
    mutation: Mutation
    run: str
    outcomes: dict[str, Outcome] = field(default_factory=dict)
    failures: list[tuple[str, str]] = field(default_factory=list)


EVILMOD = "from pathlib import Path\nPath({marker!r}).write_text('imported')\nclass Evil: pass\n"


def run_case(p: Pristine, m: Mutation, folder: Path, *, plot: bool = True,
             resume: bool | None = None, extend: bool = False, s3: str | None = None) -> Case:
    """Copy ``p`` into ``folder`` (new), damage it by ``m``, run the commands and judge them.
    ``resume``: also ``train --resume`` (default: where the kind was trained by the CLI);
    ``extend``: resume to more steps; ``s3``: the bucket URL for the s3 kind."""
    folder = folder.resolve()
    runs, outside, evil, cwd = (folder / n for n in ("runs", "outside", "evil", "cwd"))
    shutil.copytree(p.root, runs, symlinks=True)
    for d in (outside, evil, cwd):
        d.mkdir(parents=True)
    marker = folder / "EVIL_RAN"
    (evil / "evilmod.py").write_text(EVILMOD.format(marker=str(marker)))
    sys.dont_write_bytecode, saved = True, sys.dont_write_bytecode
    case = Case(p.kind, m, p.name)
    try:
        apply(m, runs / p.name, outside)
        target = str(runs)
        if s3 is not None:
            target = f"{s3}/{folder.name}"
            fuzz_s3.upload(runs, target)
        commands = [("check", ["check", target, "--no-progress"]),
                    ("summary", ["summary", target]),
                    ("analyze", ["analyze", target, "--out", str(folder / "out-analyze"),
                                 "--window", "all", "--grid", p.grid, "--threads", "1",
                                 "--no-progress"])]
        if plot and s3 is None:
            commands.append(("plot", ["plot", target, "--out", str(folder / "out-plot"),
                                      "--no-progress"]))
        if (p.train is not None if resume is None else resume) and s3 is None:
            commands.append(("train", p.resume(runs, extend)))
        skip = ("out-analyze", "out-plot")
        for command, argv in commands:
            before = snapshot(folder, skip) if s3 is None else fuzz_s3.objects(target)
            o = call(argv, cwd, evil)
            after = snapshot(folder, skip) if s3 is None else fuzz_s3.objects(target)
            case.outcomes[command] = o
            faults = command_faults(o, command)
            legit = command == "train" and o.code == 0 and \
                verdict(case.outcomes["check"]) in ("complete", "resumable")
            if before != after and not legit:
                faults.append(f"changed on disk: {_changed(before, after)}")
            if marker.exists():
                faults.append("evilmod was imported (code ran from data)")
                marker.unlink()
            case.failures += [(command, f) for f in faults]
        _consistency(case, runs, cwd, evil, lambda: same_analysis(
            folder / "out-analyze", reference_analysis(p, cwd, evil)))
    finally:
        sys.dont_write_bytecode = saved
    return case


_REFERENCES: dict[tuple[str, str], Path] = {}


def reference_analysis(p: Pristine, cwd: Path, evil: Path) -> Path:
    """The analysis of the undamaged run ``p`` (made once, with a case's own options)."""
    key = (str(p.root), p.name)
    if key not in _REFERENCES:
        out = p.root.parent / f"{p.root.name}-{p.name}-reference-analysis"
        o = call(["analyze", str(p.root), "--out", str(out), "--window", "all", "--grid",
                  p.grid, "--threads", "1", "--no-progress"], cwd, evil)
        assert o.code == 0 and o.error is None, f"the pristine {p.kind} run's analysis failed"
        _REFERENCES[key] = out
    return _REFERENCES[key]


def same_analysis(out: Path, reference: Path) -> bool:
    """Whether ``out/volatility.nc`` holds the reference's numbers (every variable and
    coordinate, NaN equal to NaN; attributes, which name paths and times, aside)."""
    import numpy as np
    import xarray as xr

    try:
        with xr.open_dataset(out / "volatility.nc") as a, \
                xr.open_dataset(reference / "volatility.nc") as b:
            names = sorted(a.variables)
            if names != sorted(b.variables):
                return False
            for name in names:
                x, y = a[name].values, b[name].values
                if x.shape != y.shape or a[name].dims != b[name].dims:
                    return False
                if x.dtype.kind in "fc":
                    if not np.array_equal(x, y, equal_nan=True):
                        return False
                elif not np.array_equal(x, y):
                    return False
            return True
    except (OSError, ValueError):
        return False


def _consistency(case: Case, runs: Path, cwd: Path, evil: Path, correct) -> None:
    """``correct()``: whether the case's analysis equals the undamaged run's (asked only where
    analyze accepted a run that check calls damaged: correct numbers keep the contract, e.g.
    when the damage lies in a part the analysis does not read, such as the replay memory)."""
    o = case.outcomes
    state = verdict(o["check"])
    bad = state in ("damaged", "unreadable")
    if case.mutation.damaged and state in ("complete", "resumable"):
        case.failures.append(("check", f"says {state} for a damaged run"))
    analyze = o["analyze"]
    if analyze.error is None:
        if state == "complete" and analyze.code == 2:
            case.failures.append(("analyze", "refuses a run check calls complete: "
                                  + analyze.err.strip()[:160]))
        if bad and analyze.code == 0 and not correct():
            case.failures.append(("analyze", f"analyses a run check calls {state}, and its "
                                  "numbers differ from the undamaged run's"))
    train = o.get("train")
    if train is not None and train.error is None:
        if bad and train.code == 0:
            case.failures.append(("train", f"--resume exits 0 on a run check calls {state}"))
        if train.code == 0:
            again = call(["check", str(runs), "--no-progress"], cwd, evil)
            if verdict(again) != "complete":
                case.failures.append(("train", f"--resume exits 0 but check then says "
                                      f"{verdict(again)}"))


def signature(command: str, fault: str, m: Mutation) -> str:
    """A failure with its numbers and paths blurred: one line per distinct defect."""
    text = re.sub(r"/[^\s:,()']+|(?<=Object at )\S+", "<path>", fault)
    text = re.sub(r"\d+", "N", text)
    return f"{command} | {m.cls} | {text[:150]}"


def reproduction(case: Case, command: str) -> str:
    o = case.outcomes.get(command)
    argv = " ".join(o.argv) if o else command
    return f"{case.kind}:{case.run}: {case.mutation} then volatility {argv}"
