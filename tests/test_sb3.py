"""Stable-Baselines3 runs recorded by agents.sb3.RecordRun: real short trainings (DQN on
CartPole-v1 and the swing-up, TD3 and SAC on Pendulum-v1), the recorded weights and decision
records checked against SB3's own networks after every gradient step, and the volatility
commands (analyze, movie) on them."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
import torch
import xarray as xr

sb3 = pytest.importorskip("stable_baselines3")

import volatility as vol  # noqa: E402
from agents.sb3 import RecordRun, SB3RecordError, check_spaces  # noqa: E402
from volatility.cli.main import main  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    """SB3's small networks on one thread: a second one only waits (and, on a loaded
    machine, makes a training many times slower)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def snapshot_steps(model, params):
    """Clones of ``params`` after every step of the model's (first) optimizer: what the
    network was after each gradient step, taken independently of the recorder."""
    taken = []
    model.policy.optimizer.register_step_post_hook(
        lambda *_: taken.append([p.detach().clone() for p in params]))
    return taken


@pytest.fixture(scope="module")
def cartpole(tmp_path_factory):
    """DQN on CartPole-v1 with SB3's default 64-64 network: every gradient step's weights."""
    torch.manual_seed(0)
    root = tmp_path_factory.mktemp("cartpole")
    model = sb3.DQN("MlpPolicy", "CartPole-v1", seed=0, learning_starts=200,
                    learning_rate=2e-3, train_freq=4, target_update_interval=100)
    initial = [p.detach().clone() for p in model.q_net.parameters()]
    taken = snapshot_steps(model, list(model.q_net.parameters()))
    record = RecordRun(root / "runs", evaluation_every=500, flush_every=600)
    model.learn(2000, callback=record)
    return {"model": model, "path": record.path, "initial": initial, "taken": taken,
            "root": root}


def test_a_dqn_run_holds_every_gradient_step_in_format_2(cartpole):
    path, model = cartpole["path"], cartpole["model"]
    assert path.name == "cartpole-v1-sb3-dqn-e1-s0"
    meta = json.loads((path / "run.json").read_text())
    assert meta["format_version"] == 2 and meta["status"] == "complete"
    assert meta["algorithm"] == "sb3-dqn" and meta["task"]["id"] == "gym-discrete"
    assert [v["name"] for v in meta["task"]["state"]] == ["x", "x_dot", "theta", "theta_dot"]
    assert list(meta["task"]["grid"]) == ["theta", "theta_dot"]
    model_meta = meta["decision_model"]
    assert model_meta["kind"] == "mlp" and model_meta["activation"] == "relu"
    assert model_meta["layers"] == [[4, 64], [64, 64], [64, 2]]
    assert meta["config"]["weights"] == "every" and meta["config"]["parameters"] == 4610
    assert meta["config"]["solved_threshold"] == 475.0
    assert meta["action_space"]["values"] == [-1.0, 1.0]
    assert meta["complete_updates"] == model._n_updates + 1 == len(cartpole["taken"]) + 1
    assert meta["counts"]["transitions"] == 2000 and meta["counts"]["flushes"] >= 3
    run = vol.open_run(path)
    assert run.checkpoint_every == 1 and run.decision_records is None


def test_the_recorded_weights_are_the_q_net_after_each_gradient_step(cartpole):
    run = vol.open_run(cartpole["path"])
    params = run.parameters(np.arange(run.complete_updates))  # w0, b0, w1, b1, w2, b2
    for update, state in enumerate([cartpole["initial"], *cartpole["taken"]]):
        for k, (stored, actual) in enumerate(zip(params, state)):
            expected = actual.T if k % 2 == 0 else actual
            assert torch.equal(stored[update, 0], expected), (update, k)
    final = [p.detach() for p in cartpole["model"].q_net.parameters()]
    assert torch.equal(params[0][-1, 0], final[0].T)
    # the steps of the updates: 4 env steps per gradient step after the warm-up
    assert run.steps[0] == 0 and run.steps[1] == 204 and run.steps[-1] == 2000


def test_q_read_back_is_what_sb3s_q_net_computes(cartpole):
    run = vol.open_run(cartpole["path"])
    grid = vol.StateGrid.for_run(run, {"theta": (-0.2, 0.2, 9), "theta_dot": (-2, 2, 7)})
    q = vol.q_values(run, grid, updates=[run.complete_updates - 1])
    states = torch.as_tensor(grid.states(), dtype=torch.float32).reshape(-1, 4)
    with torch.no_grad():
        expected = cartpole["model"].q_net(states).numpy()
    got = q.isel(update=0, member=0).transpose(*grid.dims, "action").values.reshape(-1, 2)
    np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-5)


def test_recording_changes_nothing_of_the_training(cartpole):
    model = sb3.DQN("MlpPolicy", "CartPole-v1", seed=0, learning_starts=200,
                    learning_rate=2e-3, train_freq=4, target_update_interval=100)
    model.learn(2000)
    for mine, recorded in zip(model.q_net.parameters(), cartpole["model"].q_net.parameters()):
        assert torch.equal(mine, recorded)


def test_transitions_training_and_evaluation_records(cartpole):
    run = vol.open_run(cartpole["path"])
    replay = run.replay
    state, following = replay["state"].values, replay["next_state"].values
    terminated = replay["terminated"].values.astype(bool)
    assert set(np.unique(replay["action"].values)) <= {-1.0, 1.0}
    training = [json.loads(line) for line in (run.path / "training.jsonl").read_text()
                .splitlines()]
    ends = np.cumsum([r["length"] for r in training]) - 1
    assert terminated.sum() == sum(r["terminated"] for r in training) > 0
    inside = np.setdiff1d(np.arange(len(state) - 1), ends)
    np.testing.assert_array_equal(following[inside], state[inside + 1])  # episodes chain
    assert [r["return"] for r in training] == [r["length"] for r in training]  # CartPole's +1s
    evaluations = [json.loads(line) for line in (run.path / "evaluation.jsonl").read_text()
                   .splitlines()]
    assert [r["step"] for r in evaluations] == [500, 1000, 1500, 2000]
    assert all(isinstance(r["env_seed"], int) and r["solved"] == (r["return"] >= 475)
               for r in evaluations)
    assert len({r["env_seed"] for r in evaluations}) == 4


def test_analyze_and_movie_work_on_a_dqn_run(cartpole, capsys):
    out = cartpole["root"] / "analysis"
    code = main(["analyze", str(cartpole["path"].parent), "--window", "all", "--out", str(out),
                 "--grid", "theta=-0.21:0.21:16,theta_dot=-2:2:16", "--no-progress"])
    assert code == 0, capsys.readouterr().err
    with xr.open_dataset(out / "volatility.nc") as ds:
        assert list(ds["run_window_updates"].values) == [vol.open_run(
            cartpole["path"]).complete_updates]
        assert float(ds["change_fraction"].max()) > 0  # Adam moves the greedy decisions
    assert (out / "index.html").is_file()
    movie = cartpole["root"] / "cartpole.mp4"
    code = main(["movie", str(cartpole["path"]), "--steps", "12", "--out", str(movie),
                 "--no-progress"])
    assert code == 0, capsys.readouterr().err
    assert movie.stat().st_size > 5_000
    frames = vol.movie_frames(cartpole["path"], steps=3, slice="fixed", width=640)
    assert frames.shape[0] == 4 and frames.shape[1] % 16 == 0 and frames.shape[2] == 640
    capsys.readouterr()
    code = main(["movie", str(cartpole["path"]), "--compare", str(cartpole["path"])])
    assert code == 2
    err = capsys.readouterr().err.strip()
    assert "--compare does not apply" in err and "\n" not in err


def test_probe_mode_keeps_decision_records_every_step(tmp_path, capsys):
    model = sb3.DQN("MlpPolicy", "CartPole-v1", seed=1, learning_starts=100,
                    learning_rate=2e-3, train_freq=2)
    taken = snapshot_steps(model, list(model.q_net.parameters()))
    record = RecordRun(tmp_path / "runs", weights="probe", checkpoint_every=100,
                       record_q=True, probe_points=8, flush_every=450, evaluation_every=0)
    model.learn(1000, callback=record)
    run = vol.open_run(record.path)
    assert run.checkpoint_every == 100 and run.complete_updates == len(taken) + 1 == 451
    kept = set(run.weight_updates.tolist())
    assert set(range(0, 451, 100)) <= kept and len(kept) <= 8  # and the last before a flush
    records = run.decision_records
    probe = torch.as_tensor(records["probe_state"].values)
    assert probe.shape == (64, 4)  # the 8 x 8 probe grid, the run's default grid
    assert run.meta["decision_records"]["grid"]["axes"]["theta"][2] == 8
    net = sb3.DQN("MlpPolicy", "CartPole-v1").q_net
    greedy, q = records["greedy"].values, records["q"].values
    for update in (1, 37, 200, 450):
        with torch.no_grad():
            for p, value in zip(net.parameters(), taken[update - 1]):
                p.copy_(value)
            expected = net(probe)
        np.testing.assert_array_equal(greedy[update, 0], expected.argmax(1).numpy())
        np.testing.assert_allclose(q[update, 0], expected.T.numpy(), rtol=2e-3, atol=2e-3)
    out = tmp_path / "analysis"
    code = main(["analyze", str(record.path), "--window", "all", "--out", str(out),
                 "--no-progress"])
    assert code == 0, capsys.readouterr().err
    with xr.open_dataset(out / "volatility.nc") as ds:  # every update, from the records
        assert list(ds["run_window_updates"].values) == [451]


@pytest.fixture(scope="module")
def swingup(tmp_path_factory):
    """DQN on the swing-up env (32-32 network), recorded with the house's evaluation."""
    import agents  # noqa: F401  (registers agents:CartPoleSwingUp-v0)

    root = tmp_path_factory.mktemp("swingup")
    model = sb3.DQN("MlpPolicy", "agents:CartPoleSwingUp-v0", seed=0, learning_starts=500,
                    learning_rate=1e-3, train_freq=8, policy_kwargs={"net_arch": [32, 32]})
    record = RecordRun(root / "runs")
    model.learn(2000, callback=record)
    return {"model": model, "path": record.path, "root": root}


def test_a_swingup_run_is_evaluated_with_the_house_protocol(swingup):
    run = vol.open_run(swingup["path"])
    assert run.name == "swingup-sb3-dqn-e1-s0" and run.task == "swingup"
    assert run.meta["task"]["start_state"][2] == pytest.approx(np.pi)
    assert run.solved_threshold == 1800.0
    evaluations = [json.loads(line) for line in (run.path / "evaluation.jsonl").read_text()
                   .splitlines()]
    assert [r["step"] for r in evaluations] == [1000, 2000]  # after every 1000-step "episode"
    for record in evaluations:  # the rollout of the recorded weights gives the same return
        again = vol.trajectory(run, record["update"], steps=2000)
        assert again.attrs["return"] == record["return"]
        assert record["length"] == 2000 and record["first_up_step"] >= -1


def test_analyze_and_the_swingup_movie_work_on_it(swingup, capsys):
    out = swingup["root"] / "analysis"
    code = main(["analyze", str(swingup["path"]), "--window", "all", "--out", str(out),
                 "--grid", "theta=-pi:pi:16,theta_dot=-10:10:16", "--no-progress"])
    assert code == 0, capsys.readouterr().err
    with xr.open_dataset(out / "volatility.nc") as ds:
        assert float(ds["change_fraction"].max()) > 0
    movie = swingup["root"] / "swingup.mp4"
    code = main(["movie", str(swingup["path"]), "--slice", "fixed", "--window", "all",
                 "--grid", "theta=-pi:pi:16,theta_dot=-10:10:16", "--steps", "6", "--out",
                 str(movie), "--no-progress"])
    assert code == 0, capsys.readouterr().err
    assert movie.stat().st_size > 5_000


@pytest.mark.parametrize("algorithm", ["TD3", "SAC"])
def test_actor_critic_records_on_pendulum(algorithm, tmp_path):
    cls = getattr(sb3, algorithm)
    model = cls("MlpPolicy", "Pendulum-v1", seed=0, learning_starts=100,
                policy_kwargs={"net_arch": [32, 32]})
    writer = capture_logger(model)
    record = RecordRun(tmp_path, weights="probe", checkpoint_every=40, probe_size=50,
                       evaluation_every=150, flush_every=120, live=True)
    model.learn(300, callback=record, log_interval=1)
    run = vol.open_run(record.path)
    name = algorithm.lower()
    assert run.name == f"pendulum-v1-sb3-{name}-e2-s0" and run.ensemble_size == 2
    assert run.meta["decision_model"]["kind"] == "actor-critics"
    assert run.complete_updates == model._n_updates + 1 == 201
    records = run.decision_records
    probe = records["probe_state"].values
    assert probe.shape == (50, 3)
    action, critic_q = records["action"].values, records["critic_q"].values  # [U, A, P], [U, M, P]
    # the last record is SB3's final actor and critics, by SB3's own networks
    with torch.no_grad():
        states = torch.as_tensor(probe)
        u = model.actor(states, deterministic=True) if name == "sac" else model.actor(states)
        q = torch.cat(model.critic(states, u), 1).T.numpy()
    np.testing.assert_allclose(action[-1], 2 * u.T.numpy(), rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(critic_q[-1], q, rtol=1e-6, atol=1e-6)
    # every kept checkpoint, evaluated by the ddpg decision model, gives its record
    for update in run.weight_updates:
        a, values = run.network(int(update)).evaluate(probe)
        np.testing.assert_allclose(a.T, action[update], rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(values, critic_q[update], rtol=1e-4, atol=1e-4)
    moved = np.abs(np.diff(action, axis=0)).max(axis=(1, 2)) > 0
    if name == "td3":  # the actor moves on every second gradient step (policy_delay 2) only
        assert moved[1::2].all() and not moved[0::2].any()
    else:
        assert moved.all()
    evaluations = [json.loads(line) for line in (run.path / "evaluation.jsonl").read_text()
                   .splitlines()]
    assert [r["step"] for r in evaluations] == [150, 300]
    assert all(len(r["rewards"]) == r["length"] == 200 for r in evaluations)
    # every evaluation's weights are kept (49 and 199 are no multiple of 40), so it rolls out
    from volatility.stats.rollout import rollout

    assert [r["update"] for r in evaluations] == [49, 199]
    assert set(r["update"] for r in evaluations) <= set(run.weight_updates.tolist())
    for index, recorded in enumerate(evaluations):
        episode = rollout(run, evaluation=index, warn=False)
        assert episode.attrs["update"] == recorded["update"]
        assert episode.attrs["return"] == pytest.approx(recorded["return"], rel=1e-4)
    # the live view: the moved fraction at the analysis's default tolerance, per update
    from agents.sb3.live import MOVE_TOLERANCE_FRACTION
    from volatility.data.spaces import TOLERANCE_FRACTION, default_tolerance
    from volatility.stats.box import action_change, moved_fraction

    assert MOVE_TOLERANCE_FRACTION == TOLERANCE_FRACTION
    tolerance = default_tolerance([-2.0], [2.0])
    change = action_change(records["action"])
    churn = moved_fraction(change, tolerance).values
    changed = (change > tolerance).values
    # (a row per 200-step episode; SAC's actor moves by less than the tolerance per step)
    check_live_view(live_rows(writer, 1), churn, changed, moved=name == "td3")
    # and the saturated fraction of the newest update's probe actions, as the analysis counts it
    from agents.core.saturation import saturated_fraction

    for row in live_rows(writer, 1):
        update = int(row["decisions/update"])
        want = float(np.nanmax(saturated_fraction(action[update], [-2.0], [2.0])))
        assert row["decisions/saturated_fraction"] == pytest.approx(want, abs=1e-12)


def test_a_killed_recording_leaves_a_readable_run(tmp_path):
    script = textwrap.dedent(f"""
        import stable_baselines3 as sb3
        from agents.sb3 import RecordRun
        model = sb3.DQN("MlpPolicy", "CartPole-v1", seed=0, learning_starts=100)
        model.learn(10**6, callback=RecordRun({str(tmp_path)!r}, flush_every=200))
    """)
    child = subprocess.Popen([sys.executable, "-c", script], cwd=ROOT,
                             stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    run_json = tmp_path / "cartpole-v1-sb3-dqn-e1-s0" / "run.json"
    deadline = time.monotonic() + 60
    try:
        while time.monotonic() < deadline:
            try:
                if json.loads(run_json.read_text())["counts"]["flushes"] >= 3:
                    break
            except (OSError, ValueError, KeyError):
                pass
            assert child.poll() is None, child.stderr.read().decode()
            time.sleep(0.05)
        else:
            pytest.fail("no third flush within 60 s")
    finally:
        os.kill(child.pid, signal.SIGKILL)
        child.wait()
    from agents.core.integrity import check_run

    meta = json.loads(run_json.read_text())
    assert meta["status"] == "running"
    assert check_run(run_json.parent, meta, decode=True) == []
    run = vol.open_run(run_json.parent)
    assert run.complete_updates == meta["counts"]["updates"] >= 2
    assert run.parameters([run.complete_updates - 1])[0].shape == (1, 1, 4, 64)


def test_what_cannot_be_recorded_is_refused_in_one_line(tmp_path):
    import gymnasium as gym

    model = sb3.DQN("MlpPolicy", "FrozenLake-v1", learning_starts=10)
    with pytest.raises(SB3RecordError, match="needs a 1-D Box observation") as error:
        model.learn(20, callback=RecordRun(tmp_path))
    assert "\n" not in str(error.value)
    pendulum = gym.make("Pendulum-v1")
    with pytest.raises(SB3RecordError, match="the DQN recorder needs Discrete actions") as error:
        check_spaces("dqn", pendulum.observation_space, pendulum.action_space, "Pendulum-v1")
    assert "\n" not in str(error.value)
    cartpole = gym.make("CartPole-v1")
    with pytest.raises(SB3RecordError, match="needs 1-D Box actions"):
        check_spaces("td3", cartpole.observation_space, cartpole.action_space)
    with pytest.raises(SB3RecordError, match="weights="):
        RecordRun(tmp_path, weights="sometimes")
    model = sb3.DQN("MlpPolicy", "CartPole-v1", learning_starts=10, seed=0)
    model.learn(20, callback=RecordRun(tmp_path, evaluation_every=0))
    with pytest.raises(SB3RecordError, match="already holds a run .*force=True"):
        model.learn(20, callback=RecordRun(tmp_path, evaluation_every=0))
    again = RecordRun(tmp_path, evaluation_every=0, force=True)
    model.learn(30, callback=again)
    assert vol.open_run(again.path).meta["counts"]["transitions"] == model.num_timesteps >= 30
    with pytest.raises(SB3RecordError, match="one learn"):
        model.learn(20, callback=again)
    from stable_baselines3.common.env_util import make_vec_env

    vec = sb3.DQN("MlpPolicy", make_vec_env("CartPole-v1", n_envs=2))
    with pytest.raises(SB3RecordError, match="n_envs=1"):
        vec.learn(20, callback=RecordRun(tmp_path / "vec"))


def test_the_pages_example_runs(tmp_path):
    page = (ROOT / "docs" / "sb3.md").read_text()
    train, analyse = [block.split("```", 1)[0] for block in page.split("```python\n")[1:3]]
    assert len([line for line in train.splitlines() if line.strip()]) <= 15
    out = str(tmp_path / "runs" / "sb3")
    assert '"runs/sb3"' in train and "20_000" in train
    exec(train.replace('"runs/sb3"', repr(out)).replace("20_000", "1_200"), {})
    exec(analyse.replace('"runs/sb3/', f'"{out}/'), {})
    run = vol.open_run(Path(out) / "cartpole-v1-sb3-dqn-e1-s0")
    assert run.complete_updates == 1 + (1200 - 1000) // 4


def test_a_big_network_gets_decision_records(tmp_path):
    model = sb3.DQN("MlpPolicy", "CartPole-v1", seed=0, learning_starts=50, train_freq=10,
                    policy_kwargs={"net_arch": [256, 256]})
    record = RecordRun(tmp_path, evaluation_every=0)
    model.learn(100, callback=record)
    run = vol.open_run(record.path)
    assert run.meta["config"]["weights"] == "probe" and run.checkpoint_every == 1000
    assert run.meta["config"]["parameters"] == 67_586
    assert list(run.weight_updates) == [0, run.complete_updates - 1]  # update 0, the last
    assert run.decision_records["greedy"].shape == (run.complete_updates, 1, 32 * 32)


class Captured:
    """An SB3 logger output that keeps every row SB3 dumps (what TensorBoard would get)."""

    def __init__(self):
        self.rows: list[dict] = []

    def write(self, key_values, key_excluded, step=0):
        self.rows.append({**key_values, "_step": step})

    def close(self):
        pass


def capture_logger(model) -> Captured:
    from stable_baselines3.common.logger import KVWriter, Logger

    class Writer(Captured, KVWriter):
        pass

    writer = Writer()
    model.set_logger(Logger(folder=None, output_formats=[writer]))
    return writer


def live_rows(writer: Captured, least: int = 3) -> list[dict]:
    rows = [r for r in writer.rows if "decisions/churn" in r]
    assert len(rows) >= least, writer.rows  # SB3 dumped rows with the live view
    return rows


def check_live_view(rows: list[dict], churn: np.ndarray, changed: np.ndarray,
                    moved: bool = True) -> None:
    """Each row's live values against ``churn [U]`` (NaN at update 0) and ``changed [U, P]``
    (the decision changes of each update against the one before; row 0 unused) counted by the
    analysis's own functions on the recorded probe states (``moved``: some decision changed,
    so that the check is not on zeros alone)."""
    previous = 0
    for row in rows:
        update = int(row["decisions/update"])
        assert update > previous
        assert row["decisions/churn"] == pytest.approx(churn[update], abs=1e-12)
        assert row["decisions/churn_mean"] == pytest.approx(
            float(np.mean(churn[previous + 1:update + 1])), abs=1e-12)
        assert row["decisions/change_fraction"] == pytest.approx(
            float(changed[1:update + 1].mean()), abs=1e-12)
        previous = update
    assert np.nanmax(churn) > 0 or not moved


def test_probe_mode_keeps_every_evaluations_weights_and_logs_the_live_view(tmp_path):
    from volatility.stats.rollout import rollout

    model = sb3.DQN("MlpPolicy", "CartPole-v1", seed=2, learning_starts=100,
                    learning_rate=2e-3, train_freq=2)
    writer = capture_logger(model)
    record = RecordRun(tmp_path, weights="probe", checkpoint_every=100, probe_points=8,
                       evaluation_every=250, flush_every=10_000, live=True)
    model.learn(1000, callback=record, log_interval=2)
    run = vol.open_run(record.path)
    evaluations = [json.loads(line) for line in (run.path / "evaluation.jsonl").read_text()
                   .splitlines()]
    updates = [r["update"] for r in evaluations]
    assert [r["step"] for r in evaluations] == [250, 500, 750, 1000]
    assert any(u % 100 for u in updates)  # between kept checkpoints: kept for the evaluation
    assert set(updates) <= set(run.weight_updates.tolist())
    for index, recorded in enumerate(evaluations):  # each one rolls out again, as recorded
        episode = rollout(run, evaluation=index, warn=False)
        assert episode.attrs["update"] == recorded["update"]
        assert episode.attrs["return"] == recorded["return"] and episode.attrs["matches"] == 1
    # the live view: what the analysis counts on the recorded probe states
    decision = vol.probe_decisions(run, source="records")["decision"]
    churn = np.concatenate([[np.nan], vol.policy_churn(decision).values])
    values = decision.values
    changed = np.concatenate([np.zeros_like(values[:1], bool), values[1:] != values[:-1]])
    rows = live_rows(writer)
    check_live_view(rows, churn, changed)
    assert rows[-1]["decisions/change_fraction"] == pytest.approx(
        float(vol.change_fraction(decision.isel(update=slice(0, rows[-1]["decisions/update"]
                                                              + 1))).mean()), abs=1e-12)


PAPER_NUMBER = r"\bFig(ure)?s?\.? ?\d"  # Figure 6, Fig. 6a, Figures 8 and 9


def figure_texts(figures: dict) -> list[str]:
    """Every title, suptitle and legend text of matplotlib Figures."""
    texts = []
    for figure in figures.values():
        if figure._suptitle is not None:
            texts.append(figure._suptitle.get_text())
        for ax in figure.axes:
            texts.append(ax.get_title())
            legend = ax.get_legend()
            texts += [t.get_text() for t in legend.get_texts()] if legend else []
    return texts


def test_a_dqn_runs_page_figures_and_summary_follow_the_run(cartpole):
    import re

    from volatility.report.analysis import analyze_folder
    from volatility.report.figures import draw_training_figures
    from volatility.stats.summary import format_table, summarize

    out = cartpole["root"] / "analysis-follow"
    analysis = analyze_folder(cartpole["path"].parent, out=out, window="all",
                              grid="theta=-0.21:0.21:12,theta_dot=-2:2:12", progress=False)
    assert not analysis.numbered  # CartPole-v1 is none of the paper's tasks
    page = (out / "index.html").read_text(encoding="utf-8")
    assert not re.search(PAPER_NUMBER, page), re.search(PAPER_NUMBER, page)
    assert not re.search(r"\{\w+\}", page)  # every template field filled
    assert "the decision-change maps over the window" in page
    assert "Q and decisions: N_e = 1" in page and "Q(a=-1) - Q(a=+1)" in page
    from volatility.report.analysis_page import PAGES

    drawn = PAGES["discrete"].draw(analysis.ds, 1, 1, numbered=False)
    texts = figure_texts(drawn)
    assert not [t for t in texts if re.search(PAPER_NUMBER, t)]
    panels = [ax.get_title() for ax in drawn["fig6b.png"].axes if ax.get_title()]
    assert panels == ["a = -1", "a = +1"]  # CartPole's two actions (the swing-up has three)
    training = draw_training_figures(cartpole["path"].parent)
    texts = figure_texts(training.figures) + list(training.captions.values()) + training.notes
    assert not [t for t in texts if re.search(PAPER_NUMBER, t)]
    assert training.captions["fig1a.png"].startswith("Mean evaluation return per ensemble")
    # the summary reports at the run's own length: 2000 steps, not the paper's 3e5
    table = format_table(summarize(cartpole["path"].parent, None, None))
    header = table.splitlines()[0]
    assert "solved by 1e+03" in header and "solved by 2e+03" in header
    assert "mean return, last 400" in header and "3e+05" not in header


def test_a_sac_runs_page_figures_and_summary_follow_the_run(tmp_path):
    import re

    from volatility.report.analysis import analyze_folder
    from volatility.report.analysis_page import PAGES
    from volatility.report.figures import draw_training_figures
    from volatility.stats.summary import format_table, summarize

    model = sb3.SAC("MlpPolicy", "Pendulum-v1", seed=0, learning_starts=100,
                    policy_kwargs={"net_arch": [16, 16]})
    record = RecordRun(tmp_path / "runs", weights="probe", checkpoint_every=40, probe_size=20,
                       evaluation_every=150)
    model.learn(300, callback=record)
    analysis = analyze_folder(tmp_path / "runs", out=tmp_path / "analysis", progress=False)
    assert not analysis.numbered and analysis.kind == "box"
    page = (tmp_path / "analysis" / "index.html").read_text(encoding="utf-8")
    assert not re.search(PAPER_NUMBER, page), re.search(PAPER_NUMBER, page)
    assert "actor-critic runs below" in page and "DDPG" not in page
    assert not re.search(r"\{\w+\}", page)
    drawn = PAGES["box"].draw(analysis.ds, 1, 1, numbered=False)
    assert not [t for t in figure_texts(drawn) if re.search(PAPER_NUMBER, t)]
    final = [ax.get_title() for ax in drawn["final_action.png"].axes if ax.get_title()]
    assert final == [f"N_e = 2: {run_action}" for run_action in
                     vol.open_run(record.path).action_space["names"]]
    training = draw_training_figures(tmp_path / "runs")
    texts = figure_texts(training.figures) + list(training.captions.values()) + training.notes
    assert not [t for t in texts if re.search(PAPER_NUMBER, t)], texts
    assert training.captions["fig4a.png"].startswith("Pendulum-v1: mean evaluation return")
    assert "after episode 0" in training.figures["fig5.png"]._suptitle.get_text()
    header = format_table(summarize(tmp_path / "runs", None, None)).splitlines()[0]
    assert "solved by 1.5e+02" in header and "solved by 3e+02" in header
    assert "mean return, last 60" in header


def test_the_live_view_counts_moves_as_the_box_analysis_does():
    from agents.sb3.live import LiveView, move_tolerance
    from volatility.stats.box import action_change, moved_fraction

    class Logger:
        def __init__(self):
            self.values, self.means = {}, {}

        def record(self, key, value):
            self.values[key] = value

        def record_mean(self, key, value):
            self.means.setdefault(key, []).append(value)

    rng = np.random.default_rng(0)
    actions = rng.normal(0, 0.15, (6, 2, 40)).cumsum(0).astype(np.float32)  # [U, A, P]
    actions[3, 1, 5] = np.nan  # a non-finite action: its two changes are not counted
    logger = Logger()
    tolerance = move_tolerance([-1, -2], [1, 2])
    assert tolerance == pytest.approx(0.05 * 3)
    view = LiveView(logger, tolerance)
    change = action_change(xr.DataArray(actions, dims=("update", "action_dim", "probe")))
    expected = moved_fraction(change, tolerance).values
    for update, decisions in enumerate(actions):
        view.add(update, decisions)
        if update:
            assert logger.values["decisions/churn"] == pytest.approx(expected[update])
    assert 0 < expected[1:].min() and expected[1:].max() < 1  # some moved, not all
    assert logger.means["decisions/churn_mean"] == pytest.approx(list(expected[1:]))
    finite = np.isfinite(change.values[1:])
    assert logger.values["decisions/change_fraction"] == pytest.approx(
        (change.values[1:] > tolerance).sum() / finite.sum())
    assert logger.values["decisions/update"] == 5


def test_the_live_view_records_the_saturated_fraction_of_box_actions():
    from agents.sb3.live import LiveView

    class Logger:
        def __init__(self):
            self.values = {}

        def record(self, key, value):
            self.values[key] = value

        record_mean = record

    logger = Logger()
    view = LiveView(logger, tolerance=0.2, bounds=([-2.0, 0.0], [2.0, 1.0]))
    view.add(0, np.array([[-2.0, -1.97, 0.0, 2.5], [0.5, 0.5, 0.5, 0.5]]))  # [A, P]
    assert logger.values["decisions/saturated_fraction"] == 0.75  # -2, -1.97 (1%), 2.5 outside
    view.add(1, np.array([[0.0, 0.0, 0.0, np.nan], [1.0, 0.0, 0.5, 0.5]]))
    assert logger.values["decisions/saturated_fraction"] == 0.5  # the highest component's
    discrete = Logger()
    LiveView(discrete).add(0, np.array([0, 1, 2]))
    assert "decisions/saturated_fraction" not in discrete.values
