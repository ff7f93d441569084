"""Faults of the output side (``volatility analyze``'s folder, the report's commands): one writer
per output folder, a folder published whole even under kill -9, stale temporaries cleaned, no
shell injection through run.json, one-line errors for a full disk, an output inside a run and an
over-budget grid. The lock and kill tests use real processes and real signals."""

import html
import json
import os
import random
import shlex
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import train_tiny_runs, tree

import volatility as vol
from volatility.cli.analyze import command_line
from volatility.cli.main import main
from volatility.data import outputs as _files
from volatility.report.analysis import FILES
from volatility.report.provenance import train_commands

GRID = "theta=-3.1416:3.1416:16,theta_dot=-10:10:12"
QUICK = ["--window", "all", "--no-progress", "--threads", "1"]
ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> Path:
    """Tiny real runs, N_e = 1 and 3, seeds 0 and 1 (every evaluation 'solves')."""
    return train_tiny_runs(tmp_path_factory.mktemp("runs"))


def environment(**extra) -> dict:
    env = dict(os.environ)
    env.pop("VOLATILITY_MEMORY_GIB", None)
    env.update(MPLBACKEND="Agg", PYTHONPATH=str(ROOT), **extra)
    return env


def cli(*argv, **extra) -> subprocess.CompletedProcess:
    """``python -m volatility ARGV`` in a real process."""
    return subprocess.run([sys.executable, "-m", "volatility", *map(str, argv)],
                          capture_output=True, text=True, timeout=180, cwd=ROOT,
                          env=environment(**extra))


def one_line_error(done: subprocess.CompletedProcess, *messages: str) -> str:
    assert done.returncode == 2, done.stderr
    assert done.stderr.count("\n") == 1 and "Traceback" not in done.stderr, done.stderr
    assert done.stderr.startswith("volatility analyze: error: "), done.stderr
    for message in messages:
        assert message in done.stderr
    return done.stderr


def files_of(folder: Path) -> dict[str, tuple[int, bytes]]:
    """Every file below ``folder``: relative name -> (inode, content)."""
    return {str(p.relative_to(folder)): (p.stat().st_ino, p.read_bytes())
            for p in sorted(folder.rglob("*")) if p.is_file()}


def leftovers(parent: Path, name: str = "analysis") -> list[str]:
    """Staging folders, old folders, lock files and temporaries of ``parent/name``."""
    found = [p.name for p in parent.iterdir() if p.name.startswith(f".{name}")]
    if (parent / name).is_dir():
        found += [p.name for p in (parent / name).iterdir() if p.name.startswith(".")]
    return found


# --- 1. one writer per output folder --------------------------------------------------------------

HOLDER = r"""
import sys, time
from pathlib import Path
from volatility.data.outputs import output_lock
with output_lock(Path(sys.argv[1])):
    print("locked", flush=True)
    time.sleep(60)
"""


def test_a_second_writer_is_refused_naming_the_holder_and_a_killed_holder_frees_the_folder(
        runs, tmp_path):
    out = tmp_path / "analysis"
    holder = subprocess.Popen([sys.executable, "-c", HOLDER, str(out)], stdout=subprocess.PIPE,
                              text=True, cwd=ROOT, env=environment())
    try:
        assert holder.stdout.readline().strip() == "locked"
        err = one_line_error(cli("analyze", runs, "--out", out, "--grid", GRID, *QUICK),
                             f"is being written by process {holder.pid}", str(out))
        assert "wait for it to finish" in err
        assert not out.exists()  # nothing computed into it, nothing written
    finally:
        holder.send_signal(signal.SIGKILL)
        holder.wait()
    # The kernel dropped the killed holder's lock: the folder is free again.
    done = cli("analyze", runs, "--out", out, "--grid", GRID, *QUICK)
    assert done.returncode == 0, done.stderr
    assert sorted(p.name for p in out.iterdir()) == sorted(FILES)
    assert leftovers(tmp_path) == []  # the lock file went with the writer


PAUSED = r"""
import os, sys, time
from pathlib import Path
import volatility.report.analysis as library
from volatility.cli.main import main
write = library._write
def paused(*args, **kwargs):
    Path(os.environ["READY"]).touch()
    while not Path(os.environ["GO"]).exists():
        time.sleep(0.05)
    return write(*args, **kwargs)
library._write = paused
sys.exit(main(sys.argv[1:]))
"""


def wait_for(path: Path, process: subprocess.Popen, timeout: float = 120) -> None:
    end = time.monotonic() + timeout
    while not path.exists():
        assert process.poll() is None, process.communicate()
        assert time.monotonic() < end, f"no {path.name}"
        time.sleep(0.02)


def test_two_analyses_of_one_folder_one_computes_and_writes_the_other_is_refused(runs,
                                                                                 tmp_path):
    out = tmp_path / "analysis"
    ready, go = tmp_path / "ready", tmp_path / "go"
    first = subprocess.Popen([sys.executable, "-c", PAUSED, "analyze", str(runs), "--out",
                              str(out), "--grid", GRID, *QUICK], stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True, cwd=ROOT,
                             env=environment(READY=str(ready), GO=str(go)))
    try:
        wait_for(ready, first)  # computed, about to write, holding the lock
        one_line_error(cli("analyze", runs, "--out", out, "--grid", GRID, *QUICK),
                       f"process {first.pid} (volatility analyze {runs}")
    finally:
        go.touch()
        stdout, stderr = first.communicate(timeout=120)
    assert first.returncode == 0, stderr
    assert sorted(p.name for p in out.iterdir()) == sorted(FILES)
    assert leftovers(tmp_path) == []


# --- 2. the folder is published whole, also under kill -9 ---------------------------------------

HOOKED = r"""
import os, sys, time
from pathlib import Path
import volatility.data.outputs as files
from volatility.cli.main import main
marks, pause = Path(os.environ["MARKS"]), float(os.environ["PAUSE"])
def mark(name):
    (marks / name).touch()
    time.sleep(pause)
if hasattr(files, "_exchange"):  # publication as one swap
    publish, exchange = files._publish, files._exchange
    def hooked_publish(staging, out):
        mark("staged")
        return publish(staging, out)
    def hooked_exchange(a, b):
        mark("linked")
        done = exchange(a, b)
        mark("swapped")
        return done
    files._publish, files._exchange = hooked_publish, hooked_exchange
else:  # a482e95's file-by-file moves into the old folder: pause after the first move
    replace, moved = os.replace, []
    def hooked_replace(a, b):
        first = Path(b).parent.name == "analysis" and not moved
        if first:
            mark("staged")
        replace(a, b)
        if first:
            moved.append(b)
            mark("linked")
    os.replace = hooked_replace
sys.exit(main(sys.argv[1:]))
"""


def grid_of(folder: Path) -> str:
    import xarray as xr

    with xr.open_dataset(folder / "volatility.nc") as ds:
        return ds.attrs["grid"]


def test_kill_9_at_any_moment_leaves_the_old_folder_or_the_new_one_never_a_mix(runs, tmp_path):
    out = tmp_path / "analysis"
    done = cli("analyze", runs, "--out", out, "--grid", GRID, *QUICK)
    assert done.returncode == 0, done.stderr
    (out / "movie-a-vs-b.mp4").write_bytes(b"a movie written by volatility movie")
    (out / "movies").mkdir()
    (out / "movies" / "clip.gif").write_bytes(b"GIF89a")
    extras = {"movie-a-vs-b.mp4", "movies/clip.gif"}
    old = files_of(out)
    rng = random.Random(9)
    outcomes = []
    # Each trial: a real analysis with another grid, killed with SIGKILL while it writes its
    # staging folder, after it, after the old files are linked in, or after the swap.
    for trial, phase in enumerate(["writing", "staged", "linked", "swapped", "writing"]):
        points = 5 + trial
        grid = f"theta=-3:3:{points},theta_dot=-10:10:{points + 1}"
        marks = tmp_path / f"marks{trial}"
        marks.mkdir()
        process = subprocess.Popen(
            [sys.executable, "-c", HOOKED, "analyze", str(runs), "--out", str(out), "--grid",
             grid, *QUICK], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, cwd=ROOT,
            env=environment(MARKS=str(marks), PAUSE="0.25"))
        if phase == "writing":  # some moment while the staging folder is being filled
            end = time.monotonic() + 120
            while not any(p.name.startswith(".analysis.partial-") for p in tmp_path.iterdir()):
                assert process.poll() is None and time.monotonic() < end
                time.sleep(0.005)
            time.sleep(rng.uniform(0, 0.3))
        else:
            wait_for(marks / phase, process)
            time.sleep(rng.uniform(0, 0.2))
        process.send_signal(signal.SIGKILL)
        process.wait()
        assert process.returncode == -signal.SIGKILL

        now = files_of(out)
        assert set(now) == set(FILES) | extras  # never a missing or a half-written set
        if now == old:
            outcomes.append("old")
        else:  # wholly new: every analysis file new, the movies the very same files
            assert all(now[f][0] != old[f][0] for f in FILES), (phase, "mixed")
            assert all(now[f] == old[f] for f in extras)
            assert grid_of(out) == vol.StateGrid.parse(grid).spec
            outcomes.append("new")
            old = now
    assert outcomes == ["old", "old", "old", "new", "old"]
    assert leftovers(tmp_path)  # the killed writers left staging folders behind ...

    done = cli("analyze", runs, "--out", out, "--grid", GRID, *QUICK)
    assert done.returncode == 0, done.stderr
    assert leftovers(tmp_path) == []  # ... which the next writer removed
    now = files_of(out)
    assert set(now) == set(FILES) | extras
    assert all(now[f] == old[f] for f in extras)
    assert grid_of(out) == vol.StateGrid.parse(GRID).spec


def test_the_fallback_publication_and_its_recovery_after_a_kill_between_the_renames(
        tmp_path, monkeypatch):
    out = tmp_path / "out"
    out.mkdir()
    (out / "keep.txt").write_text("kept")
    (out / "a.txt").write_text("old")
    monkeypatch.setattr(_files, "_exchange", lambda a, b: False)  # no renameat2 here
    with _files.staged_folder(out) as staging:
        (staging / "a.txt").write_text("new")
    assert (out / "a.txt").read_text() == "new" and (out / "keep.txt").read_text() == "kept"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]

    # Killed between "out aside" and "staging in": out is missing, both folders beside it.
    os.rename(out, tmp_path / ".out.old-abcd1234")
    (tmp_path / ".out.partial-efgh5678").mkdir()
    (tmp_path / ".out.partial-efgh5678" / "a.txt").write_text("newer")
    assert [p.name for p in _files.clean_stale(out)] == [".out.old-abcd1234",
                                                        ".out.partial-efgh5678"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]  # the old folder is back
    assert (out / "a.txt").read_text() == "new" and (out / "keep.txt").read_text() == "kept"


def test_a_folder_in_a_read_only_parent_is_written_in_place_with_the_lock_inside(
        tmp_path, monkeypatch):
    parent = tmp_path / "home"
    out = parent / "alice"
    out.mkdir(parents=True)
    (out / "a.txt").write_text("old")
    (out / ".partial-abcd1234").mkdir()  # a killed in-place writer's staging folder
    access = os.access
    monkeypatch.setattr(os, "access", lambda path, mode: (
        Path(path) != parent and access(path, mode)))  # root may write anywhere: pretend
    with _files.output_lock(out):
        assert (out / ".output.lock").is_file() and sorted(os.listdir(parent)) == ["alice"]
        with _files.staged_folder(out) as staging:
            assert staging.parent == out
            (staging / "a.txt").write_text("new")
            (staging / "b.txt").write_text("new")
    assert sorted(os.listdir(out)) == ["a.txt", "b.txt"]  # staging and lock file gone
    assert (out / "a.txt").read_text() == "new"


def test_stale_temporaries_are_removed_but_a_live_writers_stay(tmp_path):
    out = tmp_path / "analysis"
    out.mkdir()
    stale = [out / ".m.mp4.abcd1234.mp4", out / ".index.html.x_y2z3w4.partial",
             tmp_path / ".analysis.partial-abcdefgh"]
    live = out / ".n.mp4.live1234.mp4"
    mine = [out / ".m.mp4.abcd1234.txt", out / ".hidden", out / ".gitignore"]  # not ours
    for path in [*stale[:2], live, *mine]:
        path.write_bytes(b"x")
    stale[2].mkdir()
    held = os.open(live, os.O_RDONLY)
    try:
        import fcntl

        fcntl.flock(held, fcntl.LOCK_EX)
        assert sorted(_files.clean_stale(out)) == sorted(stale)
        assert live.exists() and all(p.exists() for p in mine)
    finally:
        os.close(held)

    # staged_file removes its destination's own stale temporaries (a killed movie writer's).
    (out / ".m.mp4.qwer5678.mp4").write_bytes(b"half a movie")
    with _files.staged_file(out / "m.mp4", suffix=".mp4") as temporary:
        temporary.write_bytes(b"movie")
        assert not (out / ".m.mp4.qwer5678.mp4").exists() and temporary.exists()
    assert (out / "m.mp4").read_bytes() == b"movie"


KILLED_FILE = r"""
import sys, time
from pathlib import Path
from volatility.data.outputs import staged_file
with staged_file(Path(sys.argv[1]), suffix=".mp4") as temporary:
    temporary.write_bytes(b"half")
    print("writing", flush=True)
    time.sleep(60)
"""


def test_a_killed_movie_writers_temporary_is_removed_by_the_next_writer(tmp_path):
    path = tmp_path / "analysis" / "m.mp4"
    writer = subprocess.Popen([sys.executable, "-c", KILLED_FILE, str(path)],
                              stdout=subprocess.PIPE, text=True, cwd=ROOT, env=environment())
    assert writer.stdout.readline().strip() == "writing"
    (temporary,) = path.parent.iterdir()
    assert temporary.name.startswith(".m.mp4.") and temporary.suffix == ".mp4"
    # A live writer's temporary is left alone ...
    assert _files.remove_stale_temporaries(path, ".mp4") == [] and temporary.exists()
    writer.send_signal(signal.SIGKILL)
    writer.wait()
    # ... a killed one's goes with the next writer of that file.
    with _files.staged_file(path, suffix=".mp4") as mine:
        mine.write_bytes(b"whole")
    assert [p.name for p in path.parent.iterdir()] == ["m.mp4"]


# --- 3. commands safe to paste ------------------------------------------------------------------

INJECTED = "swingup\necho INJECTED > injected.txt\n#"


def evil_runs(runs: Path, base: Path) -> Path:
    """Copies of the tiny runs whose run.json strings and folder names would inject commands."""
    folder = base / "runs;$(touch dollar.txt)`touch tick.txt`"
    for name, changes in {
        "swingup-crowdq-e1-s0": {"task": INJECTED},
        "swingup-crowdq-e1-s1": {"algorithm": "crowdq; touch semicolon.txt\ntouch nl.txt"},
        "swingup-crowdq-e3-s0": {"sampling": "uniform\ntouch sampling.txt"},
        "swingup-crowdq-e3-s1": {"epsilon": "$(touch eps.txt)", "evil\rkey": "x\x1b[2J"},
    }.items():
        place = folder / ("-dash" if name.endswith("e3-s1") else "") / name
        shutil.copytree(runs / name, place)
        meta = json.loads((place / "run.json").read_text())
        for key, value in changes.items():
            if key == "task":  # format 2: the task is an object; its id is the string
                meta["task"]["id"] = value
            elif key == "algorithm":
                meta[key] = value
            else:
                meta["config"][key] = value
        (place / "run.json").write_text(json.dumps(meta))
    return folder


def run_in_bash(lines: list[str], cwd: Path) -> list[list[str]]:
    """Run the lines in bash with ``volatility`` recording its arguments; return the calls."""
    script = "\n".join(['volatility() { printf "%s\\0" "$@" >> calls; printf "\\n" >> calls; }',
                        *lines, ""])
    check = subprocess.run(["bash", "-n"], input=script, text=True, capture_output=True)
    assert check.returncode == 0, check.stderr
    done = subprocess.run(["bash"], input=script, text=True, capture_output=True, cwd=cwd)
    assert done.returncode == 0, done.stderr
    calls = (cwd / "calls").read_text().split("\n")[:-1] if (cwd / "calls").exists() else []
    return [call.split("\0")[:-1] for call in calls]


def test_the_commands_block_quotes_every_value_and_withholds_control_characters(runs,
                                                                                 tmp_path):
    folder = evil_runs(runs, tmp_path)
    collection = vol.open_runs(folder)
    lines = train_commands(collection)
    assert all("\n" not in line and "\r" not in line and "\x1b" not in line for line in lines)
    for line in lines:  # one command or one comment each
        assert line.startswith("#") or shlex.split(line)[:2] == ["volatility", "train"]
    shown = "\n".join(lines)
    assert "swingup\\necho INJECTED > injected.txt\\n#" in shown  # the task, escaped
    assert "withheld" in shown and "\\n" in shown

    cwd = tmp_path / "shell"
    cwd.mkdir()
    calls = run_in_bash(lines, cwd)
    assert sorted(p.name for p in cwd.iterdir()) == ["calls"]  # nothing else ran
    (call,) = calls  # only the N_e = 3 seed 1 command is whole: its values are quoted
    assert call[:2] == ["train", "swingup"] and call[call.index("--epsilon") + 1] == (
        "$(touch eps.txt)")
    assert call[-2:] == ["--out", str(folder / "-dash")]
    assert "evil\\rkey='x\\x1b[2J'" in shown  # a setting without a flag, in a safe comment


def test_the_page_of_evil_runs_pastes_safely_into_bash(runs, tmp_path):
    folder = evil_runs(runs, tmp_path)
    out = tmp_path / "analysis"
    argv = ["analyze", str(folder / "-dash"), "--out", str(out), "--grid", GRID, *QUICK]
    assert main(argv) == 0
    text = (out / "index.html").read_text(encoding="utf-8")
    blocks = [html.unescape(block.split("</code>")[0]).splitlines()
              for block in text.split('<pre class="commands"><code>')[1:]]
    cwd = tmp_path / "shell"
    cwd.mkdir()
    calls = run_in_bash([line for block in blocks for line in block], cwd)
    assert sorted(p.name for p in cwd.iterdir()) == ["calls"]
    assert calls[0] == argv  # this analysis, word for word


def test_a_command_line_with_a_control_character_is_withheld():
    from argparse import Namespace

    from volatility.report.page import Report, shell_comment, shell_join, unsafe_in_shell

    args = Namespace(argv=["analyze", "runs\ntouch x"])
    line = command_line(args)
    assert line.startswith("# ") and "\n" not in line and "withheld" in line
    assert command_line(Namespace(argv=["analyze", "my runs;$(x)"])) == (
        "volatility analyze 'my runs;$(x)'")
    for char in "\n\r\0\x1b\x7f\u2028\u202e\udcff":
        assert unsafe_in_shell(f"a{char}b")
        with pytest.raises(ValueError):
            shell_join(["echo", f"a{char}b"])
        assert "\n" not in shell_comment(f"a{char}b") and unsafe_in_shell(
            shell_comment(f"a{char}b")) is None
    page = Report("x").commands(["echo ok", "echo a\necho INJECTED"]).render()
    block = html.unescape(page.split("<code>")[1].split("</code>")[0]).splitlines()
    assert block[0] == "echo ok" and block[1].startswith("# ") and len(block) == 2


# --- 4. faults: one line, exit 2, the previous analysis intact ----------------------------------


def test_a_netcdf_failure_is_one_line_and_the_previous_analysis_stays(runs, tmp_path, capsys,
                                                                      monkeypatch):
    import xarray as xr

    out = tmp_path / "analysis"
    assert main(["analyze", str(runs), "--out", str(out), "--grid", GRID, *QUICK]) == 0
    before = files_of(out)
    capsys.readouterr()

    def full(self, path, *args, **kwargs):
        Path(path).write_bytes(b"CDF half")
        raise RuntimeError("NetCDF: HDF error")  # what netCDF4 raises on a full disk

    monkeypatch.setattr(xr.Dataset, "to_netcdf", full)
    assert main(["analyze", str(runs), "--out", str(out), "--grid", GRID, *QUICK]) == 2
    err = capsys.readouterr().err
    assert "volatility.nc: NetCDF: HDF error" in err and "free some space" in err
    assert err.count("\n") == 1 and "Traceback" not in err
    assert files_of(out) == before and leftovers(tmp_path) == []


@pytest.fixture
def small_disk(tmp_path):
    """A 3 MiB tmpfs (skipped where it cannot be mounted)."""
    disk = tmp_path / "disk"
    disk.mkdir()
    mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=3m", "tmpfs", str(disk)],
                             capture_output=True)
    if mounted.returncode != 0:
        pytest.skip("cannot mount a tmpfs here (needs root)")
    try:
        yield disk
    finally:
        subprocess.run(["umount", "-l", str(disk)], check=False)


def test_a_full_disk_while_writing_volatility_nc_is_one_line_and_keeps_the_old_folder(
        runs, small_disk):
    out = small_disk / "analysis"
    done = cli("analyze", runs, "--out", out, "--grid", GRID, *QUICK)
    assert done.returncode == 0, done.stderr
    before = files_of(out)
    filler = os.open(small_disk / "filler", os.O_WRONLY | os.O_CREAT)
    try:  # fill the disk to the last byte
        while True:
            os.write(filler, b"\1" * 4096)
    except OSError:
        pass
    finally:
        os.close(filler)
    err = one_line_error(cli("analyze", runs, "--out", out, "--grid", GRID, *QUICK),
                         "cannot write the analysis into", "free some space")
    assert "(volatility.nc: the disk is full: 0.0 MiB free" in err
    assert files_of(out) == before
    assert sorted(p.name for p in small_disk.iterdir()) == ["analysis", "filler"]


def test_an_output_inside_a_run_or_holding_runs_or_a_file_is_refused(runs, tmp_path, capsys):
    run = runs / "swingup-crowdq-e1-s0"
    before = tree(runs)
    (tmp_path / "taken").write_text("x")
    for out, message in [(run / "checkpoints.zarr", "lies inside the run directory"),
                         (tmp_path / "taken", "is not a folder")]:  # real processes
        one_line_error(cli("analyze", runs, "--out", out, "--grid", GRID, *QUICK), message)
    for out, message in [(run / "new" / "folder", "lies inside the run directory"),
                         (run, "is a run directory"), (runs, "holds the run")]:
        assert main(["analyze", str(runs), "--out", str(out), "--grid", GRID, *QUICK]) == 2
        err = capsys.readouterr().err
        assert message in err and err.count("\n") == 1
    assert tree(runs) == before and tree(tmp_path) == ["taken"]


def test_one_run_directory_still_gets_its_default_analysis_folder(runs, tmp_path, capsys):
    run = shutil.copytree(runs / "swingup-crowdq-e3-s0", tmp_path / "run")
    assert main(["analyze", str(run), "--grid", GRID, *QUICK]) == 0
    assert sorted(p.name for p in (run / "analysis").iterdir()) == sorted(FILES)


# --- 5. the memory budget ---------------------------------------------------------------------


def test_an_over_budget_grid_is_refused_up_front_with_the_largest_that_fits(runs, tmp_path):
    out = tmp_path / "analysis"
    started = time.monotonic()
    err = one_line_error(cli("analyze", runs, "--out", out, "--grid",
                             "theta=-3:3:20000,theta_dot=-10:10:20000", *QUICK),
                         "--grid: 20000 x 20000 = 400,000,000 cells need about",
                         "over the budget of 4.0 GiB", "VOLATILITY_MEMORY_GIB")
    assert time.monotonic() - started < 60 and not out.exists()
    largest = err.split("fits is ")[1].split(" ")[0]
    grid = vol.StateGrid.parse(largest)
    assert grid.shape[0] == grid.shape[1] > 100
    one_line_error(cli("analyze", runs, "--out", out, "--grid", GRID, *QUICK,
                       VOLATILITY_MEMORY_GIB="lots"), "VOLATILITY_MEMORY_GIB='lots' is not")
    one_line_error(cli("analyze", runs, "--out", out, "--grid", GRID, *QUICK,
                       VOLATILITY_MEMORY_GIB="0.0001"), "over the budget of 0.1 MiB")


def test_the_estimate_grows_with_the_grid_and_the_suggestion_fits(monkeypatch):
    from volatility.stats.qvalues import (
        MEMORY_BUDGET_GIB,
        check_grid_budget,
        grid_working_set_bytes,
        memory_budget_bytes,
    )

    sizes = [grid_working_set_bytes(n * n, 20, 3, 50) for n in (16, 64, 256, 1024)]
    assert sizes == sorted(sizes) and sizes[-1] > 4 * 2**30 > sizes[1]
    assert grid_working_set_bytes(64 * 64, 20, 3, 50, hidden=64) > sizes[1]
    monkeypatch.delenv("VOLATILITY_MEMORY_GIB", raising=False)
    assert memory_budget_bytes() == MEMORY_BUDGET_GIB * 2**30
    monkeypatch.setenv("VOLATILITY_MEMORY_GIB", "16")
    assert memory_budget_bytes() == 16 * 2**30
    grid = vol.StateGrid.parse("theta=-3:3:3000,theta_dot=-10:10:1000")
    with pytest.raises(ValueError, match="fits is theta=-3:3:") as error:
        check_grid_budget(grid, 20, 3, runs=50, budget=2**30)
    largest = vol.StateGrid.parse(str(error.value).split("fits is ")[1].split(" ")[0])
    n2, n1 = largest.shape
    assert abs(n1 / n2 - 3) < 0.05  # the same proportions
    assert check_grid_budget(largest, 20, 3, runs=50, budget=2**30) <= 2**30
    bigger = vol.StateGrid.parse(f"theta=-3:3:{n1 + 3},theta_dot=-10:10:{n2 + 1}")
    with pytest.raises(ValueError):
        check_grid_budget(bigger, 20, 3, runs=50, budget=2**30)


MEASURE = r"""
import json, resource, sys
import volatility.cli.analyze, volatility.cli.plot, volatility.stats.qvalues, netCDF4, matplotlib
import volatility.report.analysis  # numpy and xarray, loaded here before (by cli.analyze) too
matplotlib.use("Agg")
from volatility.cli.main import main
before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
code = main(sys.argv[1:])
after = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
print(json.dumps({"code": code, "kib": after - before}))
"""


def test_the_estimate_bounds_the_memory_an_analysis_takes(runs, tmp_path):
    from volatility.stats.qvalues import grid_working_set_bytes

    points = 200
    argv = ["analyze", str(runs), "--out", str(tmp_path / "a"), "--grid",
            f"theta=-3:3:{points},theta_dot=-10:10:{points}", *QUICK]
    done = subprocess.run([sys.executable, "-c", MEASURE, *argv], capture_output=True,
                          text=True, timeout=300, cwd=ROOT, env=environment())
    assert done.returncode == 0, done.stderr
    measured = json.loads(done.stdout.splitlines()[-1])
    assert measured["code"] == 0
    estimate = grid_working_set_bytes(points * points, 3, 3, 4, sizes=2, updates=7)
    assert measured["kib"] * 1024 <= estimate


def test_an_output_folder_holding_the_working_folder_is_refused(runs, tmp_path):
    here = tmp_path / "here"
    (here / "inside").mkdir(parents=True)
    done = subprocess.run([sys.executable, "-m", "volatility", "analyze", str(runs), "--window",
                           "all", "--out", str(here), "--no-progress"], capture_output=True,
                          text=True, timeout=180, cwd=here / "inside", env=environment())
    one_line_error(done, "current folder")
    assert (here / "inside").is_dir() and os.listdir(here) == ["inside"]
