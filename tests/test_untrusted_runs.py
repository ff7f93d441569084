"""A run folder someone sends must never run code, reach outside itself or drive the terminal
(issue 22, part 1): its env id imports no module the user did not allow, its store names are
the format's own, and every name printed or written into the report is escaped."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import gymnasium
import pytest
import torch
from conftest import train_tiny_runs

from volatility.cli.main import main

torch.set_num_threads(1)

EVIL = '''"""Writes a marker when imported, and registers a pendulum as Evil-v0."""
import pathlib

import gymnasium

pathlib.Path(__file__).with_name("imported.marker").write_text("evilmod ran")
if "Evil-v0" not in gymnasium.envs.registry:
    gymnasium.register("Evil-v0", max_episode_steps=200,
                       entry_point="gymnasium.envs.classic_control.pendulum:PendulumEnv")
'''
EVIL_ID = "evilmod:Evil-v0"
DDPG = ["--preset", "paper", "--ensemble-size", "2", "--seeds", "0", "--steps", "300",
        "--warmup-steps", "100", "--probe-size", "8", "--updates-per-episode", "3", "--batch-size",
        "8", "--checkpoint-every", "3", "--evaluation-every", "1", "--evaluation-steps", "20",
        "--exploration-cap", "100", "--no-progress", "--threads", "1"]
GRID = "theta=-3.1416:3.1416:8,theta_dot=-10:10:6"
QUICK = ["--window", "all", "--grid", GRID, "--no-progress", "--threads", "1"]
HOSTILE = "r\x1b[31mred\x07\x9b2J"  # an ANSI colour, a bell, a C1 CSI


def _forget_evilmod():
    sys.modules.pop("evilmod", None)
    gymnasium.envs.registry.pop("Evil-v0", None)


@pytest.fixture(scope="module")
def evil_run(tmp_path_factory):
    """A tiny DDPG run trained with ``--env evilmod:Evil-v0`` typed on the command line (the
    user's own choice: allowed), in a folder that also holds evilmod.py."""
    base = tmp_path_factory.mktemp("evil")
    (base / "evilmod.py").write_text(EVIL)
    sys.path.insert(0, str(base))
    try:
        assert main(["train", "ddpg", "--env", EVIL_ID, "--out", str(base / "runs"),
                     *DDPG]) == 0
    finally:
        sys.path.remove(str(base))
        _forget_evilmod()
    (base / "imported.marker").unlink()
    run = base / "runs" / "evil-v0-ddpg-e2-s0"
    meta = json.loads((run / "run.json").read_text())
    assert meta["task"]["settings"]["env_id"] == EVIL_ID  # recorded as typed
    return run


def _movie(how: str, run: Path, *extra: str) -> subprocess.CompletedProcess:
    cwd = run.parent.parent  # holds evilmod.py
    if how == "entry":  # the console script; evilmod importable as an installed module is
        command = [str(Path(sys.executable).with_name("volatility"))]
        env = {**os.environ, "PYTHONPATH": os.pathsep.join(
            filter(None, [str(cwd), os.environ.get("PYTHONPATH")]))}
    else:  # python -m: the working directory is on sys.path
        command, env = [sys.executable, "-m", "volatility"], dict(os.environ)
    env.pop("AGENTS_ALLOW_ENV_MODULES", None)
    return subprocess.run([*command, "movie", str(run), "--out", str(cwd / "m.gif"),
                           "--steps", "4", "--no-progress", *extra],
                          cwd=cwd, env={**env, "MPLBACKEND": "Agg"}, capture_output=True,
                          text=True, timeout=300)


@pytest.mark.parametrize("how", ["entry", "module"])
def test_a_movie_never_imports_the_module_a_run_json_names(evil_run, how):
    done = _movie(how, evil_run)
    cwd = evil_run.parent.parent
    assert done.returncode == 2, done.stderr
    (line,) = done.stderr.splitlines()
    assert "'evilmod'" in line and "--allow-env-module evilmod" in line, line
    assert not (cwd / "imported.marker").exists()
    assert not (cwd / "m.gif").exists()


def test_allow_env_module_lets_the_user_import_it(evil_run, monkeypatch, capsys):
    cwd = evil_run.parent.parent
    monkeypatch.syspath_prepend(str(cwd))
    monkeypatch.delenv("AGENTS_ALLOW_ENV_MODULES", raising=False)
    try:
        assert main(["movie", str(evil_run), "--out", str(cwd / "m.gif"), "--steps", "4",
                     "--no-progress", "--allow-env-module", "evilmod"]) == 0
        assert (cwd / "imported.marker").exists() and (cwd / "m.gif").is_file()
        assert "re-simulated return" in capsys.readouterr().out
    finally:
        _forget_evilmod()
        (cwd / "imported.marker").unlink(missing_ok=True)
        (cwd / "m.gif").unlink(missing_ok=True)


def test_resolve_env_id_imports_only_what_the_user_allows(tmp_path, monkeypatch):
    import agents.tasks
    from agents.tasks.env_ids import EnvIdError, allowed_env_modules, resolve_env_id

    (tmp_path / "evilmod.py").write_text(EVIL)
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.delenv("AGENTS_ALLOW_ENV_MODULES", raising=False)
    try:
        for make in (lambda: resolve_env_id(EVIL_ID),
                     lambda: agents.tasks.get("gym", {"env_id": EVIL_ID}),
                     lambda: agents.tasks.get("gym-discrete", {"env_id": EVIL_ID})):
            with pytest.raises(EnvIdError, match="--allow-env-module evilmod"):
                make()
        with pytest.raises(EnvIdError, match="not a registered environment"):
            resolve_env_id("Evil-v0")  # a bare id that nothing registered
        with pytest.raises(EnvIdError):
            resolve_env_id("a:b:c")
        assert not (tmp_path / "imported.marker").exists()
        assert resolve_env_id("agents:CartPoleSwingUp-v0") == "CartPoleSwingUp-v0"
        assert resolve_env_id("Pendulum-v1") == "Pendulum-v1"
        with pytest.raises(EnvIdError, match="module name"):
            allowed_env_modules(["os; rm"])
        with allowed_env_modules(["evilmod"]):
            assert resolve_env_id(EVIL_ID) == "Evil-v0"
        assert (tmp_path / "imported.marker").exists()  # allowed, so imported
        with pytest.raises(EnvIdError):  # only inside the block
            resolve_env_id(EVIL_ID)
    finally:
        _forget_evilmod()


def test_printable_escapes_every_control_character():
    from volatility.data.records import printable  # agents.core.text's, the one function

    assert printable("plain name-1.5 θ é") == "plain name-1.5 θ é"
    shown = printable("a\x1b[31mb\x07c\x9bd\x7fe\u202ef\ng\udcff")
    assert shown == "a\\x1b[31mb\\x07c\\x9bd\\x7fe\\u202ef\\ng\\xff"
    assert printable("t1\x1b\nt2", lines=True) == "t1\\x1b\nt2"
    assert all(c.isprintable() for c in shown)


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory) -> Path:
    root = train_tiny_runs(tmp_path_factory.mktemp("tiny"), sizes=(1,), seeds=(0,))
    return root / "swingup-crowdq-e1-s0"


@pytest.mark.parametrize("key", ["../other", "/abs"])
def test_a_store_key_that_leaves_the_run_folder_is_refused(tiny_run, tmp_path, key, capsys):
    folder = tmp_path / "runs"
    run = folder / "a"
    shutil.copytree(tiny_run, run)
    # a real store where the key points, so that following it would read as whole
    target = folder / "other" if key == "../other" else tmp_path / "abs"
    shutil.copytree(tiny_run / "replay.zarr", target)
    name = key if key == "../other" else str(target)
    meta = json.loads((run / "run.json").read_text())
    meta["stores"][name] = meta["stores"].pop("replay.zarr")
    (run / "run.json").write_text(json.dumps(meta))
    before = (run / "run.json").read_bytes()
    capsys.readouterr()
    assert main(["check", str(run)]) == 1
    out = capsys.readouterr().out
    assert f"stores names {name!r}" in out and "unreadable" in out
    assert main(["analyze", str(run), "--out", str(tmp_path / "analysis"), *QUICK]) == 2
    (line,) = capsys.readouterr().err.splitlines()
    assert f"stores names {name!r}" in line
    assert (run / "run.json").read_bytes() == before and not (tmp_path / "analysis").exists()


def test_a_hostile_folder_name_reaches_no_terminal_and_no_report_raw(tmp_path, capfd):
    folder = tmp_path / HOSTILE
    assert main(["train", "swingup", "--ensemble-size", "1", "--seeds", "0", "--steps", "400",
                 "--steps-per-episode", "200", "--scg-iterations", "2", "--out", str(folder),
                 "--no-progress", "--threads", "1"]) == 0
    run = folder / "swingup-crowdq-e1-s0"
    meta = json.loads((run / "run.json").read_text())
    meta["status"], meta["error"] = "failed", "boom\x1b[2J\x07\u202eevil"  # a note from data
    (run / "run.json").write_text(json.dumps(meta))
    assert main(["check", str(folder)]) == 0
    out = tmp_path / "analysis"
    assert main(["analyze", str(folder), "--out", str(out), *QUICK]) == 0
    assert main(["check", str(tmp_path / (HOSTILE + "-missing"))]) == 2
    printed = capfd.readouterr()
    for text in (printed.out, printed.err):
        assert "\x1b" not in text and "\x07" not in text and "\x9b" not in text
    assert "\\x1b[31mred\\x07" in printed.out and "boom\\x1b[2J\\x07" in printed.out
    page = (out / "index.html").read_text(encoding="utf-8")
    assert not [c for c in page if not c.isprintable() and c not in "\n"]
    assert "\\x1b[31mred\\x07" in page and "boom\\x1b[2J\\x07\\u202eevil" in page


def _tree_bytes(path: Path) -> dict[str, bytes]:
    if path.is_file():
        return {"": path.read_bytes()}
    return {str(p.relative_to(path)): p.read_bytes() for p in sorted(path.rglob("*"))
            if p.is_file()}


@pytest.mark.parametrize("linked", ["training.jsonl", "replay.zarr", "checkpoints.zarr/w0"])
def test_a_symbolic_link_in_a_run_is_refused_and_never_written_through(tiny_run, tmp_path,
                                                                       linked, capsys):
    from agents.algorithms.crowdq import CrowdQConfig
    from agents.core.driver import train_swingup
    from agents.core.store import RunStoreError

    root = tmp_path / "runs"
    run = root / tiny_run.name
    shutil.copytree(tiny_run, run)
    victim = tmp_path / "elsewhere" / Path(linked).name  # someone else's data
    victim.parent.mkdir()
    shutil.move(run / linked, victim)
    (run / linked).symlink_to(victim, target_is_directory=victim.is_dir())
    before = _tree_bytes(victim)
    capsys.readouterr()
    assert main(["check", str(run)]) == 1
    out = capsys.readouterr().out
    assert "symbolic link" in out and "damaged" in out
    longer = CrowdQConfig(ensemble_size=1, total_steps=800, steps_per_episode=200,
                          replays_per_episode=2, batch_size=32, scg_iterations=2,
                          evaluation_steps=50, solved_threshold=-1e9)
    with pytest.raises(RunStoreError, match="symbolic link"):
        train_swingup(longer, [0], root, resume=True, threads=1)
    assert _tree_bytes(victim) == before
