"""report/provenance.py: the train commands and the provenance of runs."""

import json

import matplotlib

matplotlib.use("Agg")

from conftest import copy_runs, edit_meta  # noqa: E402

import volatility as vol  # noqa: E402


def test_train_commands_flag_what_train_can_set_and_name_the_rest(runs, tmp_path):
    from volatility.report.provenance import seed_ranges, train_commands

    assert seed_ranges([8, 0, 1, 2, 5, 7]) == "0-2,5,7-8" and seed_ranges([3]) == "3"
    mine = copy_runs(runs, tmp_path / "runs" / "mine", "*e1*")
    other = copy_runs(runs, tmp_path / "runs" / "other", "*e3-s1")
    for run in mine.iterdir():
        meta = json.loads((run / "run.json").read_text())
        meta["task"]["settings"]["restitution"] = 1.0
        meta["task"]["settings"]["gravity"] = 9.81
        meta["config"]["epsilon"] = 0.05
        (run / "run.json").write_text(json.dumps(meta))
    edit_meta(other / "swingup-crowdq-e3-s1", algorithm="dqn")
    lines = train_commands(vol.open_runs(tmp_path / "runs"))
    # the task's settings first, then the learner's, each in its declared order
    assert lines[0] == (f"volatility train swingup --ensemble-size 1 --seeds 0-1 --steps 600 "
                        f"--restitution 1.0 --scg-iterations 2 --epsilon 0.05 "
                        f"--steps-per-episode 200 --out {mine}")
    assert "task.gravity=9.81" in lines[1] and "restitution" not in lines[1]
    assert lines[2].startswith("# swingup-dqn-e3 (seeds 1, in ") and "another tool" in lines[2]
    assert len(lines) == 3


def test_provenance_reads_informational_fields_of_any_type(tmp_path):
    """(issue 22, found by the fuzz harness) run.json ``versions`` and ``group`` are not checked
    by the format; a list or a string there is shown as unknown ('?'), not a traceback."""
    import json

    from conftest import train_tiny_runs

    from volatility.data.runs import open_runs
    from volatility.report.provenance import training_provenance

    root = train_tiny_runs(tmp_path / "runs", sizes=(1,), seeds=(0,))
    path = next(root.iterdir()) / "run.json"
    meta = json.loads(path.read_text())
    path.write_text(json.dumps({**meta, "versions": [12680442], "group": "x"}))
    (line,) = training_provenance(open_runs(root))
    assert "crowd-volatility ?, commit ?, ? torch thread(s)" in line
