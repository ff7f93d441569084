"""`volatility analyze`: every file from tiny real runs, the page and its commands, bad inputs."""

import json
import subprocess
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import pytest  # noqa: E402
import xarray as xr  # noqa: E402
from conftest import copy_runs, edit_meta, tree  # noqa: E402

from volatility.cli.main import main  # noqa: E402
from volatility.report.analysis import FILES  # noqa: E402

GRID = "theta=-3.1416:3.1416:16,theta_dot=-10:10:12"
QUICK = ["--window", "all", "--grid", GRID, "--no-progress", "--threads", "1"]


# --- the command on real runs -----------------------------------------------------------------


def test_analyze_writes_every_file_and_the_dataset_reopens(runs, tmp_path, capsys):
    out = tmp_path / "analysis"
    assert main(["analyze", str(runs), "--out", str(out), *QUICK]) == 0
    printed = capsys.readouterr()
    assert sorted(p.name for p in out.iterdir()) == sorted(FILES)
    assert tree(tmp_path) == sorted(["analysis", *(f"analysis/{f}" for f in FILES)])  # no temp
    for name in FILES:
        if name.endswith(".png"):
            assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    header, row1, row3 = printed.out.splitlines()[2:5]
    assert "ensemble size" in header and "max change fraction" in header
    assert "mean churn" in header and "analysed" in header
    assert row1.split()[:4] == ["1", "2", "2", "2"] and row3.split()[:4] == ["3", "2", "2", "2"]

    with xr.open_dataset(out / "volatility.nc") as ds:
        cells = ("theta_dot", "theta")
        for name, dims in {"q_final": ("ensemble_size", "action", *cells),
                           "q_surface": ("ensemble_size", *cells),
                           "q_difference": ("ensemble_size", *cells),
                           "decision_changes": ("ensemble_size", *cells),
                           "change_fraction": ("ensemble_size", *cells),
                           "majority_size": ("ensemble_size", *cells),
                           "churn_mean": ("ensemble_size",), "runs_total": ("ensemble_size",),
                           "runs_analyzed": ("ensemble_size",), "runs_solved": ("ensemble_size",),
                           "run_churn": ("run", "window_update")}.items():
            assert ds[name].dims == dims, name
        assert ds["ensemble_size"].values.tolist() == [1, 3]
        assert ds.sizes["theta"] == 16 and ds.sizes["theta_dot"] == 12
        assert ds["theta_dot"].attrs["units"] == "rad/s"
        assert ds.attrs["window"] == "all" and json.loads(ds.attrs["left_out"]) == []


def test_analyze_replaces_its_files_and_keeps_others_in_the_default_folder(runs, tmp_path,
                                                                          capsys):
    root = copy_runs(runs, tmp_path / "runs", "*e3*")
    edit_meta(root / "swingup-crowdq-e3-s1", status="running")
    out = root / "analysis"  # the default
    out.mkdir()
    (out / "mine.txt").write_text("keep")
    (out / "fig6a.png").write_text("stale")
    assert main(["analyze", str(root), *QUICK]) == 0
    printed = capsys.readouterr().out
    assert sorted(p.name for p in out.iterdir()) == sorted([*FILES, "mine.txt"])
    assert (out / "mine.txt").read_text() == "keep"
    assert (out / "fig6a.png").read_bytes()[:4] == b"\x89PNG"
    assert not [p for p in root.iterdir() if p.name.startswith(".")]  # no staging folder left
    assert "Figure 6 (fig6a-d) shows N_e = 3" in printed and "no N_e = 1 runs" in printed
    assert "is running (still being written?)" in printed


def test_analyze_writes_a_page_of_every_figure_the_table_and_the_commands(runs, tmp_path,
                                                                           capsys):
    import html
    import shlex

    from volatility.cli.main import build_parser
    from volatility.cli.train import config_from_args
    from volatility.report.page import referenced_files

    out = tmp_path / "analysis"
    argv = ["analyze", str(runs), "--out", str(out), *QUICK]
    assert main(argv) == 0
    printed = capsys.readouterr().out
    assert "index.html" in printed.splitlines()[0]
    text = (out / "index.html").read_text(encoding="utf-8")
    shown = referenced_files(text)
    assert sorted(shown) == sorted(f for f in FILES if f not in ("index.html", "forgetting.md"))
    assert all((out / name).is_file() for name in shown)
    assert "<script" not in text and "://" not in text

    summary = printed.splitlines()[2:5]
    for row in summary[1:]:
        for cell in row.split():
            assert f'<td class="number">{cell}</td>' in text
    for column in ("ensemble size", "max change fraction", "mean churn"):
        assert f"<th>{column}</th>" in text
    assert "Figure 6: N_e = 1" in text and "Figure 7: N_e = 3" in text
    assert html.escape(f"volatility {shlex.join(argv)}") in text

    # One train command per configuration, with the flags it has for the runs' settings.
    commands = [html.unescape(line) for line in text.split('<pre class="commands"><code>')[2]
                .split("</code>")[0].splitlines()]
    trains = [c for c in commands if c.startswith("volatility train")]
    assert len(trains) == 2 and len(commands) == 4  # and a comment on the unflagged settings
    assert trains[0] == (f"volatility train swingup --ensemble-size 1 --seeds 0-1 --steps 600 "
                         f"--scg-iterations 2 --steps-per-episode 200 --out {runs}")
    assert "batch_size=32" in commands[1] and "no flag" in commands[1]
    args = build_parser().parse_args(shlex.split(trains[1])[1:])
    config = config_from_args(args, args.ensemble_size[0])
    assert (config.ensemble_size, config.total_steps, config.scg_iterations) == (3, 600, 2)
    assert args.seeds == ["0-1"] and Path(args.out) == runs


def test_the_command_line_is_rebuilt_when_analyze_is_called_from_python(runs, tmp_path, capsys):
    from volatility.cli.analyze import command_line, run_analyze
    from volatility.cli.main import build_parser

    args = build_parser().parse_args(["analyze", str(runs), "--out", str(tmp_path / "o"),
                                      *QUICK])
    assert command_line(args) == (f"volatility analyze {runs} --out {tmp_path / 'o'} --grid "
                                  f"{GRID} --threads 1 --window all --no-progress")
    assert run_analyze(args) == 0
    capsys.readouterr()
    assert "--threads 1 --window all --no-progress" in (tmp_path / "o" / "index.html").read_text()
    spaced = build_parser().parse_args(["analyze", "my runs", "--fixed", "x=1"])
    assert command_line(spaced) == "volatility analyze 'my runs' --fixed x=1"


# --- bad input: one line, exit status 2, nothing written --------------------------------------


def never_solved(run: Path) -> None:
    lines = [json.loads(line) for line in (run / "evaluation.jsonl").read_text().splitlines()]
    text = "".join(json.dumps({**line, "solved": False}) + "\n" for line in lines)
    (run / "evaluation.jsonl").write_text(text)
    meta = json.loads((run / "run.json").read_text())
    meta["counts"]["evaluation_bytes"] = len(text.encode())
    meta["config"]["solved_threshold"] = 1e9
    (run / "run.json").write_text(json.dumps(meta))


def make_case(case: str, runs: Path, base: Path) -> tuple[Path, list[str]]:
    """A runs folder and the extra arguments of one bad input."""
    folder = base / "runs"
    if case == "missing folder":
        return base / "nowhere", []
    folder.mkdir()
    if case == "no runs":
        return folder, []
    if case in ("corrupt run.json", "foreign run.json", "zero complete updates"):
        copy_runs(runs, folder, "*e1-s0")
        run = folder / "swingup-crowdq-e1-s0"
        if case == "corrupt run.json":
            (run / "run.json").write_text('{"format": "crowd-volatility-run", ')
        elif case == "foreign run.json":
            (run / "run.json").write_text(json.dumps({"format": "someone-elses", "seed": 0}))
        else:
            edit_meta(run, complete_updates=0)
        return folder, []
    copy_runs(runs, folder, "*e1*")
    if case == "never solved":
        for run in folder.iterdir():
            never_solved(run)
        return folder, ["--window", "solved"]
    return folder, {
        "unknown --grid variable": ["--grid", "phi=0:1:4,theta=-3:3:4"],
        "unknown --fixed variable": ["--grid", GRID, "--fixed", "y=0"],
        "malformed --grid": ["--grid", "theta=-3:3"],
        "malformed --window": ["--window", "soon"],
        "empty window": ["--window", "1e7:2e7"],
        "solved window before step 1e5": ["--window", "solved"],
        "zero threads": ["--threads", "0"],
    }[case]


@pytest.mark.parametrize("case, message", [
    ("missing folder", "does not exist"),
    ("no runs", "no runs below"),
    ("corrupt run.json", "is corrupt"),
    ("foreign run.json", "not a crowd-volatility-run file"),
    ("zero complete updates", "zero complete updates"),
    ("unknown --grid variable", "--grid: unknown state variable 'phi'"),
    ("unknown --fixed variable", "--fixed: unknown state variable 'y'"),
    ("malformed --grid", "--grid: malformed grid axis"),
    ("malformed --window", "--window: malformed window"),
    ("empty window", "holds fewer than two updates in every one of the 2 runs"),
    ("solved window before step 1e5", "step >= 100000"),
    ("never solved", "none of the 2 runs below"),
    ("zero threads", "--threads must be at least 1"),
])
def test_bad_input_is_one_line_exit_2_and_writes_nothing(runs, tmp_path, capsys, case, message):
    folder, extra = make_case(case, runs, tmp_path)
    before = tree(tmp_path)
    argv = ["analyze", str(folder), "--no-progress", *extra]
    if "--grid" not in extra:
        argv += ["--grid", GRID]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("volatility analyze: error: ") and message in err
    assert err.count("\n") == 1 and "Traceback" not in err
    assert tree(tmp_path) == before  # no analysis folder, no temporary folder


def test_an_output_path_that_is_a_file_is_refused(runs, tmp_path, capsys):
    (tmp_path / "taken").write_text("x")
    assert main(["analyze", str(runs), "--out", str(tmp_path / "taken"), *QUICK]) == 2
    assert "is not a folder" in capsys.readouterr().err
    assert tree(tmp_path) == ["taken"]


def test_the_console_script_exits_2_without_a_traceback(tmp_path):
    code = "import sys; from volatility.cli.main import main; sys.exit(main(sys.argv[1:]))"
    done = subprocess.run([sys.executable, "-c", code, "analyze", str(tmp_path / "nowhere")],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and "Traceback" not in done.stderr
    assert done.stderr.count("\n") == 1 and "does not exist" in done.stderr


def test_help_names_every_option(capsys):
    with pytest.raises(SystemExit):
        main(["analyze", "--help"])
    text = capsys.readouterr().out
    for option in ("--out", "--grid", "--fixed", "--window", "--threads", "--no-progress"):
        assert option in text


def test_a_failure_while_writing_leaves_nothing_behind(runs, tmp_path, capsys, monkeypatch):
    from matplotlib.figure import Figure

    def full_disk(self, path, **kwargs):
        if Path(path).name == "fig7a.png":
            raise OSError(28, "No space left on device")
        Path(path).write_bytes(b"png")

    monkeypatch.setattr(Figure, "savefig", full_disk)
    assert main(["analyze", str(runs), "--out", str(tmp_path / "analysis"), *QUICK]) == 2
    err = capsys.readouterr().err
    assert "No space left on device" in err and err.count("\n") == 1
    assert tree(tmp_path) == []
