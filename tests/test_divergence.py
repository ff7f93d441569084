"""Non-finite training is a failure, not a result (issue 22, part 4).

Settings must be finite; a learner whose loss or weights become non-finite stops the run with
status ``diverged`` naming the update, keeping (and flushing) every whole episode before it;
run files are standard JSON; check, summary and analyze name diverged runs and non-finite
updates.
"""

from __future__ import annotations

import dataclasses
import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import zarr

from agents.algorithms.crowddqn import CrowdDQNConfig
from agents.algorithms.crowdq import CrowdQConfig
from agents.algorithms.ddpg import CrowdDDPG, DDPGConfig
from agents.core.divergence import Diverged, check_update
from agents.core.driver import plan_ddpg, train_ddpg, train_swingup
from agents.core.store import RunGroupWriter, RunStoreError, write_json_atomic
from agents.optim import SCG
from volatility.cli.main import main

sys.path.insert(0, str(Path(__file__).parent))
from test_box import write_ddpg_run  # noqa: E402

torch.set_num_threads(1)

SETTINGS = {"evaluation_steps": 60, "exploration_cap": 80}
SMALL = DDPGConfig.preset("paper", ensemble_size=2, total_steps=420, warmup_steps=150, probe_size=8,
                   updates_per_episode=6, batch_size=8, evaluation_every=2,
                   checkpoint_every=4, hidden=(8, 6))
TINY = ["train", "ddpg", "--preset", "paper", "--ensemble-size", "2", "--seeds", "0", "--steps",
        "500", "--warmup-steps", "150", "--probe-size", "16", "--updates-per-episode", "5",
        "--batch-size", "8", "--checkpoint-every", "3", "--evaluation-every", "2",
        "--evaluation-steps", "80", "--exploration-cap", "60", "--flush-every", "1",
        "--no-progress", "--threads", "1"]


def strict_json(text: str):
    """``json.loads`` that refuses ``NaN``, ``Infinity`` and ``-Infinity``."""
    def refuse(name):
        raise ValueError(f"non-standard JSON constant {name}")
    return json.loads(text, parse_constant=refuse)


def strict_run_files(run: Path) -> dict:
    """run.json and every record line, parsed strictly; run.json returned."""
    for name in ("training.jsonl", "evaluation.jsonl"):
        for line in (run / name).read_text().splitlines():
            strict_json(line)
    return strict_json((run / "run.json").read_text())


def all_finite_stores(run: Path, meta: dict) -> None:
    """Every committed row of every float array of the run's stores is finite."""
    for store, spec in meta["stores"].items():
        rows = meta["counts"][spec["rows"]]
        group = zarr.open_group(run / store, mode="r")
        for name, array in group.arrays():
            if np.issubdtype(array.dtype, np.floating) and array.shape and \
                    (array.metadata.dimension_names or [""])[0] in ("update", "transition"):
                assert np.isfinite(array[:rows]).all(), f"{store}/{name}"


# --- settings must be finite ----------------------------------------------------------------


@pytest.mark.parametrize("argv", [
    ["train", "ddpg", "--actor-learning-rate", "inf"],
    ["train", "ddpg", "--critic-learning-rate", "nan"],
    ["train", "swingup-pixels", "--learning-rate=-inf"],
    ["train", "swingup", "--epsilon", "nan"],
])
def test_a_non_finite_flag_is_refused_in_one_line_creating_nothing(argv, tmp_path, capsys):
    out = tmp_path / "runs"
    with pytest.raises(SystemExit) as exit_:
        main([*argv, "--out", str(out), "--no-progress"])
    err = capsys.readouterr().err.strip()
    assert exit_.value.code == 2 and len(err.splitlines()) == 1
    assert argv[2].split("=")[0] in err and "not a finite number" in err
    assert not out.exists()


@pytest.mark.parametrize("config, field, value", [
    (DDPGConfig, "actor_learning_rate", math.inf),
    (DDPGConfig, "critic_learning_rate", math.inf),
    (DDPGConfig, "solved_threshold", math.nan),
    (CrowdDQNConfig, "adam_eps", math.nan),
    (CrowdDQNConfig, "adam_betas", (0.9, math.inf)),
    (CrowdQConfig, "solved_threshold", -math.inf),
    (CrowdQConfig, "epsilon_final", math.nan),
])
def test_every_learner_config_refuses_non_finite_settings(config, field, value):
    with pytest.raises(ValueError, match=f"{field} must be a finite number"):
        config(**{field: value})


def test_run_json_is_written_as_standard_json_or_not_at_all(tmp_path):
    path = tmp_path / "run.json"
    path.write_text("{}")
    with pytest.raises(RunStoreError, match=r"config\.lr is inf"):
        write_json_atomic(path, {"config": {"lr": math.inf}})
    assert path.read_text() == "{}" and sorted(p.name for p in tmp_path.iterdir()) == ["run.json"]


# --- a diverged learner stops the run ---------------------------------------------------------


def test_the_check_names_the_first_non_finite_part_and_its_seeds():
    loss = torch.ones(3, 4)  # [seed, member], as the swing-up crowd's SCG loss
    loss[2, 1] = math.inf
    weights = [torch.ones(3, 4, 5), torch.full((3, 2), 3e38)]  # a sum overflows: still finite
    check_update(7, [0, 1, 5], td_loss=torch.ones(3), weights=weights)
    with pytest.raises(Diverged, match="update 7: scg loss is not finite .* seed 5") as error:
        check_update(7, [0, 1, 5], weights=weights, scg_loss=loss)
    assert error.value.record() == {"update": 7, "what": "scg loss", "seeds": [5]}
    weights[0][0, 3, 4] = math.nan
    with pytest.raises(Diverged, match="weights is not finite .* seed 0"):
        check_update(7, [0, 1, 5], scg_loss=torch.ones(3, 4), weights=weights)


def nan_loss_at(monkeypatch, update: int) -> None:
    """Make DDPG's critic loss NaN at ``update`` (the weights stay as they would be)."""
    original = CrowdDDPG._update

    def patched(self):
        critic, actor = original(self)
        return (math.nan, actor) if self.updates + 1 == update else (critic, actor)
    monkeypatch.setattr(CrowdDDPG, "_update", patched)


def test_ddpg_stops_diverged_at_the_nan_update_and_keeps_every_episode_before(tmp_path,
                                                                               monkeypatch):
    (straight,) = train_ddpg(SMALL, [0], tmp_path / "straight", settings=SETTINGS,
                             flush_every=100)
    nan_loss_at(monkeypatch, 9)  # the 3rd update of the second episode that updates
    with pytest.raises(RunStoreError) as error:
        train_ddpg(SMALL, [0], tmp_path / "div", settings=SETTINGS, flush_every=1)
    run = tmp_path / "div" / straight.name
    message = str(error.value)
    assert str(run) in message and "diverged at update 9: critic loss is not finite" in message
    meta = strict_run_files(run)
    assert meta["status"] == "diverged"
    assert meta["diverged"] == {"update": 9, "what": "critic loss", "seeds": [0]}
    assert "update 9" in meta["error"]
    assert meta["counts"]["updates"] == 7  # updates 0..6: the episodes before update 9's
    all_finite_stores(run, meta)
    # volatility check: diverged, not damaged, not complete
    from volatility.data.check import check_run_folder
    result = check_run_folder(run)
    assert result.state == "diverged" and result.ok and "update 9" in result.detail
    # a resume is refused (it would diverge again); --force replaces it
    with pytest.raises(RunStoreError, match="diverged at update 9"):
        plan_ddpg(SMALL, [0], tmp_path / "div", settings=SETTINGS, resume=True)
    assert plan_ddpg(SMALL, [0], tmp_path / "div", settings=SETTINGS, force=True)[0].action \
        == "replace"
    # what was kept is the exact state before the divergence: trained on from there (as the
    # status 'running' would be), every update's decisions and every transition are those of
    # the straight run (whose checkpoint rows differ only by its flushes)
    monkeypatch.undo()
    meta["status"] = "running"
    write_json_atomic(run / "run.json", meta)
    train_ddpg(SMALL, [0], tmp_path / "div", settings=SETTINGS, flush_every=1, resume=True)
    for store in ("decisions.zarr", "replay.zarr"):
        ours, theirs = zarr.open_group(run / store, mode="r"), zarr.open_group(
            straight / store, mode="r")
        for name, array in theirs.arrays():
            assert np.array_equal(ours[name][:], array[:]), f"{store}/{name}"
    assert (run / "training.jsonl").read_text().count("\n") == \
        (straight / "training.jsonl").read_text().count("\n")


def test_crowdq_group_stops_diverged_naming_the_seed_and_update(tmp_path, monkeypatch):
    original = SCG.__call__
    calls = []

    def patched(self, params, value_and_grad):
        result = original(self, params, value_and_grad)
        calls.append(1)
        if len(calls) == 4:  # update 4: seed 1's weights become NaN
            bad = result.params[0].clone()
            bad[1, 0, 0, 0] = math.nan
            result = dataclasses.replace(result, params=[bad, *result.params[1:]])
        return result
    monkeypatch.setattr(SCG, "__call__", patched)
    config = CrowdQConfig(ensemble_size=3, total_steps=600, steps_per_episode=200,
                          replays_per_episode=2, batch_size=32, scg_iterations=2,
                          evaluation_steps=50)
    with pytest.raises(RunStoreError, match=r"diverged at update 4: weights is not finite .* "
                                            r"seed 1; .*up to 2"):
        train_swingup(config, [0, 1], tmp_path, flush_every=1, threads=1)
    for seed in (0, 1):
        run = next(tmp_path.glob(f"*-s{seed}"))
        meta = strict_run_files(run)
        assert meta["status"] == "diverged" and meta["counts"]["updates"] == 3
        assert meta["diverged"] == {"update": 4, "what": "weights", "seeds": [1]}
        all_finite_stores(run, meta)
    writer = RunGroupWriter.open_for_resume(sorted(tmp_path.glob("*-s*")))  # intact, exact
    assert writer.last_checkpoint()["w0"].isfinite().all()


def test_the_cli_exits_2_naming_the_run_and_check_summary_name_it(tmp_path, capsys):
    out = tmp_path / "runs"
    code = main([*TINY, "--actor-learning-rate", "1e30", "--critic-learning-rate", "1e30",
                 "--out", str(out)])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1
    run = next(out.iterdir())
    assert str(run) in err and "diverged at update 1" in err
    meta = strict_run_files(run)
    assert meta["status"] == "diverged" and meta["counts"]["updates"] == 1
    all_finite_stores(run, meta)
    assert main(["check", str(out), "--no-progress"]) == 0
    shown = capsys.readouterr().out
    assert f"{run.name}: diverged (training diverged at update 1" in shown
    assert "1 diverged" in shown
    assert main(["summary", str(out)]) == 0
    assert f"{run.name} diverged at update 1" in capsys.readouterr().out
    assert main([*TINY, "--actor-learning-rate", "1e30", "--critic-learning-rate", "1e30",
                 "--out", str(out), "--resume"]) == 2
    assert "diverged at update 1" in capsys.readouterr().err
    assert strict_run_files(run) == meta  # the refusal changed nothing


def test_analyze_names_non_finite_ddpg_updates_and_leaves_them_out(tmp_path):
    import volatility as vol

    run = write_ddpg_run(tmp_path, members=3, updates=9)
    before = vol.analyze(vol.open_run(run), progress=False, tolerance=0.2)
    q = zarr.open_array(run / "decisions.zarr" / "critic_q", mode="r+")
    values = q[:]
    values[3] = np.nan
    values[6, 1] = np.inf
    q[:] = values
    ds = vol.analyze(vol.open_run(run), progress=False, tolerance=0.2)
    notes = json.loads(ds.attrs["notes"])
    assert any("not finite (NaN or inf) at 2 of its 9 analysed updates (update 3, 6" in n
               for n in notes), notes
    spread = ds["run_critic_std"].values[0]
    kept = [0, 1, 2, 4, 5, 7, 8]
    assert np.isnan(spread[[3, 6]]).all() and np.isfinite(spread[kept]).all()
    assert np.isclose(ds["run_mean_critic_std"].values[0],
                      before["run_critic_std"].values[0][kept].mean())
