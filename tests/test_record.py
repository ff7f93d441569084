"""agents.record: the user's own torch modules recorded with no hand-written declaration, one
network family per test (plain MLP ensemble, LayerNorm, dueling head, GELU, a conv net on
images, an actor and critics): the toolkit's Q and actions are the modules' own outputs at
several updates, and analyze, summary, check (and movie where it applies) run on each run."""

from __future__ import annotations

import copy
import json

import gymnasium as gym
import numpy as np
import pytest
import torch
from torch import nn

import agents
import volatility as vol
from volatility.cli.main import main


@pytest.fixture(autouse=True)
def one_thread():
    """Small networks: one torch thread is fastest (and two busy cores are shared)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


CHECKED = (0, 3, 7)
"""Updates whose values are compared with the modules' own."""


class LayerNormQ(nn.Module):
    def __init__(self, n_in, n_out):
        super().__init__()
        self.body = nn.Sequential(nn.Linear(n_in, 16), nn.LayerNorm(16), nn.ReLU(),
                                  nn.Linear(16, n_out))

    def forward(self, x):
        return self.body(x)


class DuelingQ(nn.Module):
    def __init__(self, n_in, n_out):
        super().__init__()
        self.trunk = nn.Sequential(nn.Linear(n_in, 16), nn.ReLU())
        self.value, self.advantage = nn.Linear(16, 1), nn.Linear(16, n_out)

    def forward(self, x):
        h = self.trunk(x)
        a = self.advantage(h)
        return self.value(h) + a - a.mean(-1, keepdim=True)


class ConvQ(nn.Module):
    def __init__(self, n_out):
        super().__init__()
        self.conv = nn.Sequential(nn.Conv2d(1, 4, 3), nn.ReLU(), nn.Flatten())
        self.head = nn.Linear(4 * 4 * 4, n_out)

    def forward(self, x):
        return self.head(self.conv(x))


class Blob(gym.Env):
    """A 6 x 6 grey image with a lit pixel the agent moves left or right."""

    observation_space = gym.spaces.Box(0.0, 1.0, (1, 6, 6), np.float32)
    action_space = gym.spaces.Discrete(2)

    def _obs(self):
        image = np.zeros((1, 6, 6), np.float32)
        image[0, self.row, self.col] = 1.0
        return image

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.row, self.col = (int(v) for v in self.np_random.integers(0, 6, 2))
        self.t = 0
        return self._obs(), {}

    def step(self, action):
        self.col = int(np.clip(self.col + (1 if action else -1), 0, 5))
        self.t += 1
        return self._obs(), float(self.col == 5), self.col == 5, self.t >= 20, {}


def _outputs(snapshot, modules, x):
    """The modules' own outputs at ``x`` with the weights of ``snapshot`` (eval mode)."""
    out = []
    for state, module in zip(snapshot, modules):
        twin = copy.deepcopy(module)
        twin.load_state_dict(state)
        twin.eval()
        with torch.no_grad():
            out.append(twin(x))
    return out


def train_discrete(rec, nets, env, updates=8, seed=0):
    """A few real Adam steps of a DQN-style loss on random-action transitions; the modules'
    state after every update (update 0: the initial one)."""
    opt = torch.optim.Adam([p for n in nets for p in n.parameters()], lr=3e-2)
    rng = np.random.default_rng(seed)
    s, _ = env.reset(seed=seed)
    memory, step = [], 0
    snapshots = [[copy.deepcopy(n.state_dict()) for n in nets]]
    for update in range(1, updates + 1):
        for _ in range(8):
            a = int(rng.integers(env.action_space.n))
            s2, r, terminated, truncated, _ = env.step(a)
            rec.transition(s, a, r, s2, terminated)
            memory.append((np.asarray(s, np.float32), a, float(r), np.asarray(s2, np.float32)))
            step += 1
            s = env.reset(seed=seed + step)[0] if terminated or truncated else s2
        states, actions, rewards, following = (torch.as_tensor(np.array(c)) for c in
                                               zip(*memory[-32:]))
        loss = 0.0
        for net in nets:
            with torch.no_grad():
                target = rewards.float() + 0.9 * net(following).amax(1)
            loss = loss + (net(states).gather(1, actions[:, None])[:, 0] - target).square().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        rec.update(step=step, episode=update)
        snapshots.append([copy.deepcopy(n.state_dict()) for n in nets])
    return snapshots, step


def evaluate_discrete(rec, nets, env, step, env_seed=11):
    """One greedy episode of the ensemble's vote from a seeded reset, recorded."""
    obs, _ = env.reset(seed=env_seed)
    ret, length = 0.0, 0
    for _ in range(60):
        with torch.no_grad():
            x = torch.as_tensor(np.asarray(obs, np.float32))[None]
            q = torch.stack([n.eval()(x)[0] for n in nets])  # [M, A]
        from agents.core.voting import vote

        obs, r, terminated, truncated, _ = env.step(int(vote(q)))
        ret, length = ret + float(r), length + 1
        if terminated or truncated:
            break
    for n in nets:
        n.train()
    rec.evaluation(step=step, ret=ret, env_seed=env_seed, length=length)


def commands(path, tmp_path, capsys, movie: bool, grid: tuple[str, ...] = ()):
    """analyze, summary, check and a movie on the run: each exits 0 (``movie``: an episode's,
    else the decisions over training, which every run has)."""
    out = tmp_path / "analysis"
    for argv in (["analyze", str(path), "--window", "all", "--out", str(out), "--no-progress",
                  *grid],
                 ["summary", str(path.parent)], ["check", str(path.parent), "--no-progress"]):
        code = main(argv)
        assert code == 0, (argv[0], capsys.readouterr())
    assert (out / "volatility.nc").is_file() and (out / "index.html").is_file()
    film = tmp_path / "movie.mp4"
    kind = ["--steps", "6"] if movie else ["--decisions"]
    code = main(["movie", str(path), *kind, "--out", str(film), "--no-progress"])
    assert code == 0, capsys.readouterr()
    assert film.stat().st_size > 1000


def check_records(run, snapshots, nets, inputs):
    """The decision records, and vol.q_values_at_states at the kept updates (the recorded
    model's table), equal the modules' own Q at the probe states."""
    records = run.decision_records
    probe = records["probe_state"].values
    x = torch.as_tensor(probe).reshape(-1, *inputs)
    for update in CHECKED:
        own = torch.stack([q.T for q in _outputs(snapshots[update], nets, x)]).numpy()
        np.testing.assert_allclose(records["q"].values[update], own, rtol=1e-6, atol=1e-6)
        np.testing.assert_array_equal(records["greedy"].values[update], own.argmax(1))
    kept = [int(u) for u in run.weight_updates]
    table = vol.q_values_at_states(run, probe, updates=kept).values
    for row, update in enumerate(kept):
        own = torch.stack([q.T for q in _outputs(snapshots[update], nets, x)]).numpy()
        np.testing.assert_allclose(table[row], own, rtol=1e-6, atol=1e-6)
    full = vol.q_values(run, updates=kept)  # the default grid is the records' grid
    assert full.sizes["update"] == len(kept) and np.isfinite(full.values).all()
    state = json.loads((run.path / "run.json").read_text())["decision_model"]["state_dict"]
    for array, entry in state.items():  # the full state_dict, as plain arrays
        stored = run.checkpoints[array].values[-1]
        np.testing.assert_array_equal(stored, np.stack([s[entry["key"]].numpy()
                                                        for s in snapshots[kept[-1]]]))


def test_a_plain_mlp_ensemble_is_stored_as_mlp_weights(tmp_path, capsys):
    env = gym.make("Acrobot-v1")
    torch.manual_seed(0)
    nets = [nn.Sequential(nn.Linear(6, 16), nn.ReLU(), nn.Sequential(nn.Linear(16, 16),
                                                                      nn.ReLU()),
                          nn.Linear(16, 3)) for _ in range(3)]
    with agents.record(tmp_path / "runs", env, q=nets) as rec:
        snapshots, step = train_discrete(rec, nets, env)
        evaluate_discrete(rec, nets, env, step)
    run = vol.open_run(rec.path)
    assert run.name == "acrobot-v1-own-e3-s0" and run.decision_model.kind == "mlp"
    assert run.meta["decision_model"]["layers"] == [[6, 16], [16, 16], [16, 3]]
    assert run.state_variables[:2] == ("cos_theta1", "sin_theta1")
    assert list(run.meta["task"]["grid"]) == ["theta1_dot", "theta2_dot"]  # not cos x sin
    assert run.complete_updates == 9 and run.decision_records is None
    states = run.replay["state"].values[:20]
    q = vol.q_values_at_states(run, states, updates=list(CHECKED)).values
    for row, update in enumerate(CHECKED):
        own = _outputs(snapshots[update], nets, torch.as_tensor(states))
        np.testing.assert_allclose(q[row], torch.stack([o.T for o in own]).numpy(),
                                   rtol=1e-5, atol=1e-6)
    commands(rec.path, tmp_path, capsys, movie=True)


@pytest.mark.parametrize("family", ["layernorm", "dueling", "gelu"])
def test_other_q_networks_are_recorded_by_their_own_module(family, tmp_path, capsys):
    env = gym.make("CartPole-v1")
    torch.manual_seed(1)
    make = {"layernorm": lambda: LayerNormQ(4, 2), "dueling": lambda: DuelingQ(4, 2),
            "gelu": lambda: nn.Sequential(nn.Linear(4, 16), nn.GELU(), nn.Linear(16, 2))}
    nets = [make[family]() for _ in range(2)]
    rec = agents.record(tmp_path / "runs", env, q=nets, checkpoint_every=3, probe_points=8)
    snapshots, step = train_discrete(rec, nets, env)
    evaluate_discrete(rec, nets, env, step)
    rec.close()
    run = vol.open_run(rec.path)
    assert run.decision_model.kind == "recorded" and run.complete_updates == 9
    assert list(run.weight_updates) == [0, 3, 6, 8]  # every 3 and the last before the flush
    assert run.decision_records["probe_state"].shape == (64, 4)  # CartPole's grid, 8 x 8
    check_records(run, snapshots, nets, (4,))
    commands(rec.path, tmp_path, capsys, movie=False)
    code = main(["movie", str(rec.path), "--steps", "4", "--out", str(tmp_path / "m.mp4"),
                 "--no-progress"])
    err = capsys.readouterr().err.strip()
    assert code != 0 and "\n" not in err and "--decisions" in err  # a rollout needs the module


def test_a_conv_net_on_image_observations(tmp_path, capsys):
    env = Blob()
    torch.manual_seed(2)
    nets = [ConvQ(2)]
    rec = agents.record(tmp_path / "runs", env, q=nets, probe_points=6, checkpoint_every=4,
                        name="blob")
    snapshots, step = train_discrete(rec, nets, env)
    evaluate_discrete(rec, nets, env, step)
    rec.close()
    run = vol.open_run(rec.path)
    assert run.decision_model.kind == "recorded" and run.task == "own"
    assert len(run.state_variables) == 36
    check_records(run, snapshots, nets, (1, 6, 6))
    commands(rec.path, tmp_path, capsys, movie=False)


def _pendulum_actor_critics(critic_layer_norm: bool):
    actor = nn.Sequential(nn.Linear(3, 16), nn.ReLU(), nn.Linear(16, 1), nn.Tanh())
    if critic_layer_norm:
        critics = [nn.Sequential(nn.Linear(4, 16), nn.LayerNorm(16), nn.ReLU(), nn.Linear(16, 1))
                   for _ in range(2)]
    else:
        critics = [nn.Sequential(nn.Linear(4, 16), nn.ReLU(), nn.Linear(16, 1)) for _ in range(2)]
    return actor, critics


@pytest.mark.parametrize("layer_norm", [False, True], ids=["weights", "records"])
def test_an_actor_and_critics_on_pendulum(layer_norm, tmp_path, capsys):
    env = gym.make("Pendulum-v1")
    torch.manual_seed(3)
    actor, critics = _pendulum_actor_critics(layer_norm)
    opt_actor = torch.optim.Adam(actor.parameters(), lr=1e-2)
    opt_critics = torch.optim.Adam([p for c in critics for p in c.parameters()], lr=1e-2)
    rec = agents.record(tmp_path / "runs", env, actor=actor, critics=critics, probe_points=8,
                        checkpoint_every=2)
    rng = np.random.default_rng(0)
    s, _ = env.reset(seed=0)
    memory, step, snapshots = [], 0, []

    def snapshot():
        snapshots.append([copy.deepcopy(m.state_dict()) for m in (actor, *critics)])

    snapshot()
    for _update in range(1, 9):
        for _ in range(8):
            a = rng.uniform(-1, 1, 1).astype(np.float32)
            s2, r, terminated, truncated, _ = env.step(a)
            rec.transition(s, a, r, s2, terminated)
            memory.append((s.astype(np.float32), a, np.float32(r), s2.astype(np.float32)))
            step += 1
            s = s2
        S, A, R, S2 = (torch.as_tensor(np.array(c)) for c in zip(*memory[-32:]))
        with torch.no_grad():
            target = R + 0.9 * torch.stack([c(torch.cat([S2, actor(S2)], -1))[:, 0]
                                            for c in critics]).mean(0)
        loss = sum((c(torch.cat([S, A], -1))[:, 0] - target).square().mean() for c in critics)
        opt_critics.zero_grad()
        loss.backward()
        opt_critics.step()
        actor_loss = -critics[0](torch.cat([S, actor(S)], -1)).mean()
        opt_actor.zero_grad()
        actor_loss.backward()
        opt_actor.step()
        rec.update(step=step, episode=0)
        snapshot()
    obs, _ = env.reset(seed=5)
    ret = 0.0
    for _ in range(200):
        with torch.no_grad():
            obs, r, terminated, truncated, _ = env.step(actor(torch.as_tensor(obs))[None][0]
                                                        .numpy())
        ret += float(r)
    rec.evaluation(step=step, ret=ret, env_seed=5, length=200)
    rec.close()
    run = vol.open_run(rec.path)
    assert run.decision_model.kind == ("recorded" if layer_norm else "actor-critics")
    records = run.decision_records
    probe = torch.as_tensor(records["probe_state"].values)
    for update in CHECKED:
        action = _outputs(snapshots[update][:1], [actor], probe)[0]  # actor(s): [P, 1]
        q = []
        for state, critic in zip(snapshots[update][1:], critics):
            twin = copy.deepcopy(critic)
            twin.load_state_dict(state)
            with torch.no_grad():
                q.append(twin.eval()(torch.cat([probe, action], -1))[:, 0])
        np.testing.assert_allclose(records["action"].values[update], action.T.numpy(),
                                   rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(records["critic_q"].values[update], torch.stack(q).numpy(),
                                   rtol=1e-6, atol=1e-6)
        if not layer_norm:  # the reader's own evaluation of the stored weights
            policy = vol.probe_policy(run, [update], source="weights")
            np.testing.assert_allclose(policy["action"].values[0], action.T.numpy(),
                                       rtol=1e-5, atol=1e-6)
            np.testing.assert_allclose(policy["critic_q"].values[0], torch.stack(q).numpy(),
                                       rtol=1e-5, atol=1e-5)
    commands(rec.path, tmp_path, capsys, movie=not layer_norm)


def test_arguments_are_checked_in_one_line(tmp_path):
    env = gym.make("CartPole-v1")
    net = nn.Sequential(nn.Linear(4, 2))
    cases = [(dict(q="net"), "q must be a torch nn.Module"),
             (dict(q=net, weights="some"), "weights='some'"),
             (dict(q=net, checkpoint_every=0), "checkpoint_every must be an integer >= 1"),
             (dict(actor=net, critics=[net]), "takes q="),
             (dict(q=nn.Sequential(nn.Linear(4, 8), nn.GELU(), nn.Linear(8, 2)),
                   weights="every"), "weights='every' needs plain MLPs"),
             (dict(q=net, grid={"x": (0, 1, 4)}), "grid must span two")]
    for kwargs, words in cases:
        with pytest.raises(ValueError, match=words) as error:
            agents.record(tmp_path / "runs", env, **kwargs)
        assert "\n" not in str(error.value)
    with agents.record(tmp_path / "runs", env, q=net, name="one") as rec:
        with pytest.raises(ValueError, match="action must be the action index"):
            rec.transition(np.zeros(4), 5, 0.0, np.zeros(4))
        with pytest.raises(ValueError) as held:  # one writer at a time, force or not
            agents.record(tmp_path / "runs", env, q=net, name="one", force=True)
        assert "\n" not in str(held.value) and str(rec.path) in str(held.value)
        rec.update(step=1)
    with pytest.raises(ValueError, match="already holds a run; give force=True"):
        agents.record(tmp_path / "runs", env, q=net, name="one")
    agents.record(tmp_path / "runs", env, q=net, name="one", force=True).close()


def test_the_live_view_writes_churn_per_update(tmp_path):
    class Board:
        def __init__(self):
            self.scalars = []

        def add_scalar(self, tag, value, step):
            self.scalars.append((tag, value, step))

    env = gym.make("CartPole-v1")
    torch.manual_seed(4)
    nets = [nn.Sequential(nn.Linear(4, 16), nn.Tanh(), nn.Linear(16, 2)) for _ in range(3)]
    board = Board()
    with agents.record(tmp_path / "runs", env, q=nets, tensorboard=board, probe_points=8) as rec:
        snapshots, _ = train_discrete(rec, nets, env, updates=4)
    churn = [(v, s) for tag, v, s in board.scalars if tag == "volatility/churn"]
    assert len(churn) == 4 and all(0.0 <= v <= 1.0 for v, _ in churn)
    assert vol.open_run(rec.path).decision_records is None  # weights: records only live
    from agents.core.voting import vote

    states, _ = rec.task.probe_grid(8)
    x = torch.as_tensor(states)
    decisions = [vote(torch.stack(_outputs(s, nets, x)).permute(1, 0, 2)) for s in snapshots]
    expected = float((decisions[1] != decisions[0]).float().mean())
    assert churn[0][0] == pytest.approx(expected)


def test_the_example_records_an_ensemble_that_every_command_reads(tmp_path, capsys):
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parent.parent
    script = root / "docs" / "examples" / "own_ensemble.py"
    page = (root / "docs" / "own-agent.md").read_text()
    assert script.read_text().strip() in page
    assert sum("# recorder" in line for line in script.read_text().splitlines()) <= 5
    import os

    done = subprocess.run([sys.executable, str(script), str(tmp_path / "runs"), "500"],
                          capture_output=True, text=True, cwd=root,
                          env={**os.environ, "OMP_NUM_THREADS": "1"})  # small nets: one thread
    assert done.returncode == 0, done.stderr
    path = tmp_path / "runs" / "acrobot-v1-own-e3-s0"
    run = vol.open_run(path)
    assert run.decision_model.kind == "mlp" and run.ensemble_size == 3
    assert run.complete_updates == 1 + 500 - 63 and run.evaluations.sizes["evaluation"] == 1
    commands(path, tmp_path, capsys, movie=True,
             grid=("--grid", "theta1_dot=-12.6:12.6:12,theta2_dot=-28.3:28.3:12"))


def test_a_recorded_swingup_run_has_a_decisions_movie(tmp_path, capsys):
    env = gym.make("agents:CartPoleSwingUp-v0")
    torch.manual_seed(5)
    nets = [nn.Sequential(nn.Linear(4, 8), nn.SiLU(), nn.Linear(8, 3)) for _ in range(2)]
    with agents.record(tmp_path / "runs", env, q=nets, probe_points=6, checkpoint_every=2) as rec:
        snapshots, _ = train_discrete(rec, nets, env, updates=4)
    run = vol.open_run(rec.path)
    assert run.task == "swingup" and run.decision_model.kind == "recorded"
    x = torch.as_tensor(run.decision_records["probe_state"].values)
    own = torch.stack([q.T for q in _outputs(snapshots[4], nets, x)]).numpy()
    np.testing.assert_allclose(run.decision_records["q"].values[4], own, rtol=1e-6, atol=1e-6)
    film = tmp_path / "decisions.mp4"  # the decision maps over the records' grid, from its table
    code = main(["movie", str(rec.path), "--decisions", "--out", str(film), "--no-progress"])
    assert code == 0, capsys.readouterr()
    assert film.stat().st_size > 1000


def test_a_nan_member_during_recording_is_noted_and_not_voted(tmp_path, capsys):
    """A member that diverges to NaN while recording is kept as given, noted in run.json
    ``non_finite`` (as RunWriter notes it), warned about once, and given no vote."""
    env = gym.make("CartPole-v1")
    torch.manual_seed(1)
    nets = [nn.Sequential(nn.Linear(4, 8), nn.ReLU(), nn.Linear(8, 2)) for _ in range(3)]
    with pytest.warns(RuntimeWarning, match=r"update 5: the weights of member\(s\) 1 are not"):
        with agents.record(tmp_path / "runs", env, q=nets, flush_every=2) as rec:
            train_discrete(rec, nets, env, updates=4)
            with torch.no_grad():
                nets[1][2].bias[0] = float("nan")
            rec.update(step=40, episode=5)
            rec.update(step=41, episode=5)
    meta = json.loads((rec.path / "run.json").read_text())
    assert meta["non_finite"] == {"update": 5, "members": [1]}
    run = vol.open_run(rec.path)
    q = vol.q_values(run, updates=[4, 5])
    greedy = vol.greedy_actions(q)
    assert np.isfinite(greedy.isel(update=0).values).all()
    assert np.isnan(greedy.isel(update=1, member=1).values).all()
    size = vol.majority_size(q).isel(update=1).values
    assert size.max() <= 2  # two members vote at most: the NaN member is not counted
    assert main(["check", str(rec.path.parent), "--no-progress"]) == 0, capsys.readouterr()


def test_a_recorder_run_passes_check_and_a_bad_declaration_is_refused_at_creation(
        tmp_path, capsys, monkeypatch):
    """What the recorder declares is checked by the one checker when the run is created
    (agents.core.declaration.check_declaration): a run it writes is one ``volatility check``
    and ``open_run`` accept, and a declaration they would refuse is refused at the first
    update, in one line naming the field, with nothing written and the lock let go."""
    env = gym.make("CartPole-v1")
    torch.manual_seed(2)
    nets = [nn.Sequential(nn.Linear(4, 8), nn.Tanh(), nn.Linear(8, 2)) for _ in range(2)]
    with agents.record(tmp_path / "runs", env, q=nets) as rec:
        train_discrete(rec, nets, env, updates=3)
    assert main(["check", str(rec.path.parent), "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "1 run: 1 complete, 0 resumable, 0 damaged, 0 unreadable" in out, out
    vol.open_run(rec.path)

    from agents.recording.modules import QModules

    model = QModules.decision_model
    monkeypatch.setattr(QModules, "decision_model", lambda self, *a: {
        **model(self, *a), "activation": "gelu"})
    rec = agents.record(tmp_path / "bad", env, q=nets)
    with pytest.raises(ValueError, match="activation") as refused:
        rec.update(step=1)
    assert "\n" not in str(refused.value) and "damaged" not in str(refused.value)
    assert not (rec.path / "run.json").exists()
    monkeypatch.undo()
    again = agents.record(tmp_path / "bad", env, q=nets)  # the lock was let go
    again.close()
    vol.open_run(again.path)


def test_records_of_angle_features_lie_on_the_unit_circle_and_are_the_default_grid(
        tmp_path, capsys):
    """Acrobot observes cos/sin of its angles: the probe grid is its angle grid (theta1 x
    theta1_dot, the second link in line), every probe state on both circles, and the reader's
    default grid is the records' grid, to the bit."""
    env = gym.make("Acrobot-v1")
    torch.manual_seed(5)
    nets = [LayerNormQ(6, 3) for _ in range(2)]
    rec = agents.record(tmp_path / "runs", env, q=nets, probe_points=6, checkpoint_every=3)
    snapshots, step = train_discrete(rec, nets, env)
    evaluate_discrete(rec, nets, env, step)
    rec.close()
    run = vol.open_run(rec.path)
    probe = run.decision_records["probe_state"].values
    names = list(run.state_variables)
    for angle in ("theta1", "theta2"):
        c, s = probe[:, names.index(f"cos_{angle}")], probe[:, names.index(f"sin_{angle}")]
        assert np.abs(c * c + s * s - np.float32(1)).max() <= 2 * np.finfo(np.float32).eps
    grid = vol.StateGrid.for_run(run)
    assert grid.names == ("theta1", "theta1_dot") and grid.shape == (6, 6)
    np.testing.assert_array_equal(grid.states().reshape(-1, 6).astype(np.float32), probe)
    check_records(run, snapshots, nets, (6,))
    commands(rec.path, tmp_path, capsys, movie=False)
