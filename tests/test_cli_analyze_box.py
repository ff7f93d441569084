"""`volatility analyze` on DDPG runs end to end: a real tiny run of the learner, the files and
the printed table, the model against the learner's own records, and one-line errors."""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import numpy as np  # noqa: E402
import pytest  # noqa: E402
import torch  # noqa: E402
import xarray as xr  # noqa: E402
from conftest import train_tiny_runs, tree  # noqa: E402
from test_box import write_ddpg_run  # noqa: E402

import volatility as vol  # noqa: E402
from volatility.cli.main import main  # noqa: E402
from volatility.report.analysis import CONTINUOUS_FILES  # noqa: E402
from volatility.stats import box as cont  # noqa: E402

torch.set_num_threads(1)
CONTINUOUS_FIGURES = [name for name in CONTINUOUS_FILES if name.endswith(".png")]

TINY = ["--preset", "paper", "--steps", "300", "--warmup-steps", "100", "--updates-per-episode",
        "5", "--probe-size", "16", "--checkpoint-every", "4", "--evaluation-every", "1",
        "--evaluation-steps", "30", "--exploration-cap", "100", "--batch-size", "16", "--threads",
        "1", "--no-progress"]
"""A BipedalWalker run of the learner in about 2 s: 300 steps, 100 of warm-up, episodes of at
most 100 steps with 5 updates after each, weights every 4 updates."""
GRID = "hull_angle=-0.5:0.5:6,hull_angular_velocity=-0.2:0.2:5"


@pytest.fixture(scope="module")
def walker(tmp_path_factory) -> Path:
    """Real DDPG runs of the learner on BipedalWalker-v3: N_e = 1 and 2, seed 0."""
    root = tmp_path_factory.mktemp("walker")
    done = subprocess.run([sys.executable, "-m", "volatility", "train", "ddpg", "--env",
                           "BipedalWalker-v3", "--ensemble-size", "1", "2", "--seeds", "0",
                           "--out", str(root), *TINY], capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 0, done.stderr
    return root


def test_analyze_a_real_ddpg_folder_end_to_end(walker, tmp_path, capsys):
    out = tmp_path / "analysis"
    assert main(["analyze", str(walker), "--out", str(out), "--grid", GRID,
                 "--no-progress"]) == 0
    printed = capsys.readouterr().out.splitlines()
    written = sorted(p.name for p in out.iterdir())
    assert set(CONTINUOUS_FILES) <= set(written)
    assert "fig4a.png" in written  # the training figures of `volatility plot`, too
    for name in CONTINUOUS_FIGURES:
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    page = (out / "index.html").read_text()
    assert all(name in page for name in CONTINUOUS_FIGURES)
    header = next(line for line in printed if line.lstrip().startswith("ensemble size"))
    rows = printed[printed.index(header) + 1:printed.index(header) + 3]
    assert "mean moved fraction" in header and "mean critic std" in header
    assert rows[0].split()[:3] == ["1", "1", "1"] and rows[1].split()[:3] == ["2", "1", "1"]
    assert rows[0].split()[6] == "-"  # one critic: no disagreement
    with xr.open_dataset(out / "volatility.nc") as ds:
        assert ds.attrs["kind"] == "continuous" and ds.attrs["tolerance"] == pytest.approx(0.1)
        assert ds["final_action"].dims == ("ensemble_size", "action_dim",
                                           "hull_angular_velocity", "hull_angle")
        assert ds["action_dim"].values.tolist() == ["hip1", "knee1", "hip2", "knee2"]
        run = vol.open_run(next(walker.glob("*-e2-s0")))
        records = cont.probe_policy(run)
        change = cont.action_change(records["action"])
        k = int(np.flatnonzero(ds["run_ensemble_size"].values == 2)[0])
        np.testing.assert_allclose(ds["run_moved_fraction"].values[k, 1:run.complete_updates],
                                   cont.moved_fraction(change).values[1:], rtol=1e-6)
        np.testing.assert_allclose(float(ds["mean_critic_std"].sel(ensemble_size=2)),
                                   float(cont.critic_std(records["critic_q"]).mean()),
                                   rtol=1e-5)
        assert ds["run_map_pairs"].values[k] == len(run.weight_updates) - 1


def test_the_model_reproduces_the_learners_own_records(walker):
    for path in sorted(walker.glob("*-ddpg-*")):
        run = vol.open_run(path)
        weights = cont.probe_policy(run, source="weights")  # every kept checkpoint
        records = cont.probe_policy(run, weights["update"].values, source="records")
        assert len(weights["update"]) >= 3
        np.testing.assert_allclose(weights["action"].values, records["action"].values,
                                   atol=1e-5)
        np.testing.assert_allclose(weights["critic_q"].values, records["critic_q"].values,
                                   atol=1e-4, rtol=1e-4)


@pytest.fixture(scope="module")
def toys(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("toys")
    for members in (1, 2):
        write_ddpg_run(root, members=members, updates=6, checkpoint_every=2)
    return root


def test_the_tolerance_and_window_options_reach_the_analysis(toys, tmp_path, capsys):
    out = tmp_path / "a"
    assert main(["analyze", str(toys), "--out", str(out), "--tolerance", "0.5", "--window",
                 "60:90"]) == 0
    printed = capsys.readouterr()
    assert "a move is a change larger than 0.5" in printed.out
    assert "window 60:90" in printed.out
    assert "analyze" in printed.err and "update/s" in printed.err  # the progress bar
    with xr.open_dataset(out / "volatility.nc") as ds:
        assert ds.attrs["tolerance"] == 0.5 and ds["update"].values.tolist() == [1, 2, 3, 4]
    assert "--tolerance 0.5" in (out / "index.html").read_text()


@pytest.fixture(scope="module")
def swingup(tmp_path_factory) -> Path:
    """One tiny discrete-action run (the swing-up crowd Q-learner)."""
    return train_tiny_runs(tmp_path_factory.mktemp("swingup"), sizes=(1,), seeds=(0,))


def make_case(case: str, toys: Path, swingup: Path, tmp_path: Path) -> tuple[Path, list[str]]:
    if case == "mixed folder":
        folder = tmp_path / "mixed"
        shutil.copytree(toys, folder)
        for run in swingup.iterdir():
            shutil.copytree(run, folder / run.name)
        return folder, []
    if case == "tolerance on discrete runs":
        return swingup, ["--tolerance", "0.1", "--window", "all"]
    if case == "two configurations":
        folder = tmp_path / "two"
        shutil.copytree(toys, folder)
        other = write_ddpg_run(folder, members=2, seed=1, updates=6, checkpoint_every=2)
        meta = json.loads((other / "run.json").read_text())
        meta["config"]["tau"] = 0.01
        (other / "run.json").write_text(json.dumps(meta))
        return folder, []
    if case == "no records":
        folder = tmp_path / "bare"
        shutil.copytree(toys, folder)
        for run in folder.iterdir():
            meta = json.loads((run / "run.json").read_text())
            meta["decision_records"] = None
            del meta["stores"]["decisions.zarr"]
            (run / "run.json").write_text(json.dumps(meta))
        return folder, []
    return toys, {"negative tolerance": ["--tolerance", "-1"],
                  "unknown --grid variable": ["--grid", "phi=0:1:4,hull_angle=0:1:4"],
                  "empty window": ["--window", "1e7:2e7"],
                  "never solved": ["--window", "solved"],
                  "huge grid": ["--grid",
                                "hull_angle=0:1:20000,hull_angular_velocity=0:1:20000"]}[case]


@pytest.mark.parametrize("case, message", [
    ("mixed folder", "mixes 2 DDPG (box-action) run(s)"),
    ("tolerance on discrete runs", "--tolerance applies to DDPG (box-action) runs only"),
    ("negative tolerance", "--tolerance must be a finite number >= 0"),
    ("unknown --grid variable", "--grid: unknown state variable 'phi'"),
    ("empty window", "none of the 2 runs has the window"),
    ("never solved", "none of the 2 runs has the window 'solved'"),
    ("huge grid", "over the budget"),
    ("no records", "keeps no decision records"),
    ("two configurations", "ensemble size 2 come from more than one configuration"),
])
def test_bad_input_is_one_line_exit_2_and_writes_nothing(toys, swingup, tmp_path, capsys, case,
                                                         message):
    folder, extra = make_case(case, toys, swingup, tmp_path)
    capsys.readouterr()
    before = tree(tmp_path), tree(swingup)
    assert main(["analyze", str(folder), "--no-progress", *extra]) == 2
    err = capsys.readouterr().err
    assert err.startswith("volatility analyze: error: ") and message in err, err
    assert err.count("\n") == 1 and "Traceback" not in err
    assert (tree(tmp_path), tree(swingup)) == before
    if case == "mixed folder":
        assert "analyse each folder separately" in err
