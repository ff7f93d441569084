"""Figure 1 numbers from hand-made evaluation records, and reading runs by the documented format."""

import json
from pathlib import Path

import pytest

from volatility.cli.main import main
from volatility.data.records import RunError, evaluation_dataset, find_runs, read_meta
from volatility.stats.summary import format_table, summarize, summarize_run


def write_run(root: Path, ensemble_size: int, seed: int, returns: list[float],
              every: int = 10_000, threshold: float = 1800.0, extra_line: bool = False) -> Path:
    """A minimal run in the documented format, written without this package's writer."""
    run = root / f"foreign-e{ensemble_size}-s{seed}"
    run.mkdir(parents=True)
    lines = "".join(json.dumps({"step": every * (i + 1), "return": r, "update": 5 * (i + 1)})
                    + "\n" for i, r in enumerate(returns))
    if extra_line:  # a flush that never committed: beyond the byte count
        (run / "evaluation.jsonl").write_text(lines + '{"step": 1, "ret')
    else:
        (run / "evaluation.jsonl").write_text(lines)
    meta = {"format": "crowd-volatility-run", "format_version": 1, "algorithm": "other",
            "task": "swingup", "seed": seed, "ensemble_size": ensemble_size, "status": "running",
            "complete_updates": 1, "counts": {"evaluation_bytes": len(lines.encode())},
            "config": {"solved_threshold": threshold}, "network": {}}
    (run / "run.json").write_text(json.dumps(meta))
    return run


def test_solving_final_return_and_forgetting_of_one_run(tmp_path):
    run = write_run(tmp_path, 1, 0, [0, 1500, 1850, 1900, 800, 100, 1900, 1950], every=25_000)
    summary = summarize_run(evaluation_dataset(run), final_window=50_000)
    assert summary.first_solve_step == 75_000
    assert summary.forgetting_events == 2  # 800 and 100 are below 900 after solving
    assert summary.final_return == pytest.approx((1900 + 1950) / 2)  # steps 175k and 200k
    assert summary.last_step == 200_000


def test_a_run_that_never_solves_has_no_first_solve_and_no_forgetting(tmp_path):
    run = write_run(tmp_path, 1, 0, [0, 500, 100, 1700])
    summary = summarize_run(evaluation_dataset(run))
    assert summary.first_solve_step is None and summary.forgetting_events == 0


def test_group_table_counts_by_ensemble_size(tmp_path):
    write_run(tmp_path, 1, 0, [1900] + [0] * 29)                  # solves at 1e4, forgets
    write_run(tmp_path, 1, 1, [0] * 20 + [1900] * 10)             # solves at 2.1e5
    write_run(tmp_path, 5, 0, [0, 1900] + [1950] * 28)            # solves at 2e4
    write_run(tmp_path, 5, 1, [0] * 30)                           # never
    groups = summarize(tmp_path)
    assert [g.ensemble_size for g in groups] == [1, 5]
    single, crowd = groups
    assert single.solved_by == {170_000: 0.5, 300_000: 1.0}
    assert crowd.solved_by == {170_000: 0.5, 300_000: 0.5}
    assert single.median_first_solve == pytest.approx((10_000 + 210_000) / 2)
    assert single.forgetting_runs == 1 and single.forgetting_events == 29
    assert crowd.forgetting_runs == 0
    table = format_table(groups)
    assert "| 1 | 2 | 1/2 | 2/2 |" in table


def test_records_beyond_the_committed_count_are_ignored(tmp_path):
    run = write_run(tmp_path, 3, 0, [100, 200], extra_line=True)
    assert evaluation_dataset(run)["return"].values.tolist() == [100, 200]


@pytest.mark.parametrize("problem", ["missing", "empty", "corrupt", "foreign", "incomplete"])
def test_bad_run_folders_give_one_line_errors(tmp_path, capsys, problem):
    target = tmp_path / "runs"
    if problem != "missing":
        target.mkdir()
    if problem in ("corrupt", "foreign", "incomplete"):
        run = target / "r"
        run.mkdir()
        text = {"corrupt": "{not json", "foreign": json.dumps({"format": "something-else"}),
                "incomplete": json.dumps({"format": "crowd-volatility-run"})}[problem]
        (run / "run.json").write_text(text)
    with pytest.raises(RunError):
        for path in find_runs(target):
            read_meta(path)
    assert main(["summary", str(target)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err


def test_find_runs_follows_links_to_runs_gathered_elsewhere(tmp_path):
    real = write_run(tmp_path / "sweep", 20, 3, [0, 1900])
    gathered = tmp_path / "comparison"
    gathered.mkdir()
    (gathered / "a-run").symlink_to(real, target_is_directory=True)
    (gathered / "loop").symlink_to(gathered, target_is_directory=True)  # must not hang
    assert [p.name for p in find_runs(gathered)] == ["a-run"]


def test_the_steps_reported_follow_the_runs(tmp_path):
    from volatility.stats.summary import PAPER_BY, paper_task, run_steps

    write_run(tmp_path / "paper", 1, 0, [0, 1900, 1950], every=50_000)
    # the swing-up (a paper's task): its steps, given or followed
    assert [g.solved_by for g in summarize(tmp_path / "paper", None, None)] == [
        dict.fromkeys(PAPER_BY, 1.0)]
    assert "mean return, last 5e4" in format_table(summarize(tmp_path / "paper", None, None))
    run = write_run(tmp_path / "mine", 1, 0, [0, 100, 200, 500, 500], every=400)
    meta = json.loads((run / "run.json").read_text())
    meta["task"] = "gym-discrete"  # format 1: the task id; not one of the paper's
    (run / "run.json").write_text(json.dumps(meta))
    assert not paper_task("gym-discrete") and paper_task("swingup")
    assert paper_task("gym", "BipedalWalker-v3") and not paper_task("gym", "Pendulum-v1")
    assert run_steps([meta], [2000]) == ((1000, 2000), 400)
    (group,) = summarize(tmp_path / "mine", None, None, until=1600)
    assert group.solved_by == {800: 0.0, 1600: 0.0} and group.final_window == 320
    header = format_table(summarize(tmp_path / "mine", None, None)).splitlines()[0]
    assert "solved by 1e+03" in header and "solved by 2e+03" in header
    assert "mean return, last 400" in header
    assert summarize(tmp_path / "mine")[0].solved_by == dict.fromkeys(PAPER_BY, 0.0)  # given


def test_volatility_summary_follows_the_runs_unless_told(tmp_path, capsys):
    # the command line's defaults are the runs' own, as summarize(root, None, None) gives
    run = write_run(tmp_path / "mine", 1, 0, [0, 100, 200, 500, 500], every=400)
    meta = json.loads((run / "run.json").read_text())
    meta["task"] = "gym-discrete"
    (run / "run.json").write_text(json.dumps(meta))
    assert main(["summary", str(tmp_path / "mine")]) == 0
    header = capsys.readouterr().out.splitlines()[0]
    assert "solved by 1e+03" in header and "mean return, last 400" in header
    assert main(["summary", str(tmp_path / "mine"), "--by", "800", "--final-window", "800"]) == 0
    header = capsys.readouterr().out.splitlines()[0]
    assert "solved by 8e+02" in header and "mean return, last 800" in header
    write_run(tmp_path / "paper", 1, 0, [0, 1900, 1950], every=50_000)
    assert main(["summary", str(tmp_path / "paper")]) == 0
    assert "mean return, last 5e4" in capsys.readouterr().out
