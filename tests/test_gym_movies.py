"""Movies of one's own agent on any gymnasium env (issue 24, item 3): a task id of one's own that
names a gymnasium env is simulated and drawn (discrete: the env beside the decision map; box: the
env beside its traces); angle features (cos, sin) get an angle grid whose every state is on the
unit circle; the reproduction check at float32 tolerance; the decisions movie's title inside the
frame; --compare where it applies."""

import json
import math
import shutil
import warnings
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
import torch  # noqa: E402
from matplotlib.text import Text  # noqa: E402

import agents.tasks  # noqa: E402
import volatility as vol  # noqa: E402
from agents.algorithms.ddpg import DDPGConfig  # noqa: E402
from agents.core.driver import train_ddpg  # noqa: E402
from agents.core.store import ArraySpec, RunWriter  # noqa: E402
from volatility.cli.main import main  # noqa: E402
from volatility.data.records import RunError  # noqa: E402
from volatility.data.taskview import TaskView  # noqa: E402
from volatility.plots import canvas as canvas_module  # noqa: E402
from volatility.plots.movies import canvas_of  # noqa: E402
from volatility.stats import rollout as ro  # noqa: E402

torch.set_num_threads(1)
EPS32 = float(np.finfo(np.float32).eps)


def on_circle_error(grid) -> float:
    """The largest |cos^2 + sin^2 - 1| (in float32) over the grid's states, per angle."""
    states = grid.states().astype(np.float32)
    worst = 0.0
    for cos, sin in grid.angles.values():
        c = states[..., grid.state_variables.index(cos)]
        s = states[..., grid.state_variables.index(sin)]
        worst = max(worst, float(np.abs(c * c + s * s - np.float32(1)).max()))
    return worst


def view_of(task) -> TaskView:
    """The task as a reader sees it in run.json."""
    return TaskView.from_meta({"task": json.loads(json.dumps(task.to_meta()))})


# --- angle grids ------------------------------------------------------------------------------


@pytest.mark.parametrize("task_id, env_id, axes", [
    ("gym", "Pendulum-v1", ("theta", "theta_dot")),
    ("gym-discrete", "Acrobot-v1", ("theta1", "theta1_dot")),
])
def test_the_default_grid_of_angle_features_lies_on_the_unit_circle(task_id, env_id, axes):
    task = agents.tasks.get(task_id, {"env_id": env_id})
    rng = np.random.default_rng(0)  # states as the learners' probe sets are: visited ones
    env = gym.make(env_id)
    env.reset(seed=0)
    env.action_space.seed(0)
    visited = np.stack([env.step(env.action_space.sample())[0] for _ in range(60)])
    env.close()
    task.choose_grid(visited.astype(np.float64))
    grid = vol.StateGrid(task=view_of(task))
    assert grid.names == axes and grid.shape == (64, 64)
    assert grid.coords[axes[0]][[0, -1]].tolist() == [-math.pi, math.pi]
    assert on_circle_error(grid) <= 2 * EPS32  # every state: cos^2 + sin^2 == 1 in float32
    space = gym.make(env_id).observation_space
    states = grid.states().astype(np.float32).reshape(-1, grid.states().shape[-1])
    assert all(space.contains(s) for s in states[rng.choice(len(states), 50)])
    # the angle comes back from its cosine and sine
    np.testing.assert_allclose(grid.project(grid.states())[0, :, 0], grid.coords[axes[0]],
                               atol=1e-12)
    # the grid of old readers (task.grid, over the first two features) is left as it was: off
    # the circle, which is why the angle grid exists
    old = vol.StateGrid(dict(task.grid), task=None, state_variables=task.state_names)
    first, second = old.names
    c, s = (old.states()[..., old.state_variables.index(n)] for n in (first, second))
    if first.startswith("cos_") and second.startswith("sin_"):
        assert np.abs(c ** 2 + s ** 2 - 1).max() > 0.01


def test_acrobot_holds_its_second_link_in_line_at_rest_and_fixed_values_may_name_angles():
    view = view_of(agents.tasks.get("gym-discrete", {"env_id": "Acrobot-v1"}))
    grid = vol.StateGrid(task=view)
    assert grid.fixed == {"cos_theta2": 1.0, "sin_theta2": 0.0, "theta2_dot": 0.0}
    assert grid.varied == ("cos_theta1", "sin_theta1", "theta1_dot")
    assert grid.label("theta1") == "theta1 (rad)"
    bent = vol.StateGrid.parse("theta1=-pi:pi:8,theta2=-1:1:4", "theta1_dot=0.5",
                               view.state_variables, task=view)
    assert bent.fixed == {"theta1_dot": 0.5, "theta2_dot": 0.0} and on_circle_error(bent) <= \
        2 * EPS32
    turned = vol.StateGrid.parse("theta1=-pi:pi:8,theta1_dot=-1:1:4", "theta2=0.5",
                                 view.state_variables, task=view)
    assert turned.fixed["cos_theta2"] == math.cos(0.5) and turned.fixed["sin_theta2"] == \
        math.sin(0.5)
    for spec, fixed, message in (("theta1=-3:3:8,cos_theta1=-1:1:4", None, "vary one state"),
                                 ("theta1=-3:3:8,theta1_dot=-1:1:4", "sin_theta1=0",
                                  "cannot be both"),
                                 ("theta9=-3:3:8,theta1_dot=-1:1:4", None, "theta9")):
        with pytest.raises(ValueError, match=message):
            vol.StateGrid.parse(spec, fixed, view.state_variables, task=view)


def test_runs_without_coordinates_read_as_before_and_a_bad_declaration_is_named():
    task = agents.tasks.get("gym", {"env_id": "Pendulum-v1"})
    task.choose_grid(np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 1.0]]))
    meta = task.to_meta()
    assert meta["coordinates"]["grid"]["theta_dot"] == [-8.0, 8.0, 64]
    old = {k: v for k, v in meta.items() if k != "coordinates"}  # a run written before
    view = TaskView.from_meta({"task": old})
    assert dict(view.grid) == {k: tuple(v) for k, v in meta["grid"].items()} and not view.angles
    # a run whose decision records were made on task.grid keeps that grid as its default
    recorded = TaskView.from_meta({"task": meta, "decision_records": {"grid": {"axes": {}}}})
    assert dict(recorded.grid) == dict(view.grid) and recorded.angles
    bad = json.loads(json.dumps(meta))
    bad["coordinates"]["angles"]["theta"]["sin"] = "nothing"
    with pytest.raises(RunError, match="task.coordinates: angles.theta"):
        TaskView.from_meta({"task": bad})
    cartpole = agents.tasks.get("gym-discrete", {"env_id": "CartPole-v1"}).to_meta()
    assert "coordinates" not in cartpole  # no angle features: the grid as it was


# --- an agent of one's own on Acrobot-v1 ------------------------------------------------------


HIDDEN = 16


def write_own_run(path: Path, task_meta: dict, members: int = 2, updates: int = 6,
                  seed: int = 0) -> Path:
    """An ensemble of the user's own 6-16-3 tanh Q-networks, written by the public writer
    under a task id of the user's own; one evaluation (no env_seed: the public writer's)."""
    torch.manual_seed(seed)
    nets = [torch.nn.Sequential(torch.nn.Linear(6, HIDDEN), torch.nn.Tanh(),
                                torch.nn.Linear(HIDDEN, 3)) for _ in range(members)]
    dims = {"w0": ("input", "hidden0"), "b0": ("hidden0",), "w1": ("hidden0", "output"),
            "b1": ("output",)}

    def weights():
        return {n: torch.stack([list(q.parameters())[k].detach().t() for q in nets])
                for k, n in enumerate(dims)}

    arrays = {n: ArraySpec(("update", "member", *dims[n]), w.shape) for n, w in weights().items()}
    names = [v["name"] for v in task_meta["state"]]
    model = {"kind": "mlp", "layers": [[6, HIDDEN], [HIDDEN, 3]], "activation": "tanh",
             "output": "q", "action_input": False,
             "inputs": [{"name": n, "scale": 1.0} for n in names]}
    space = {"kind": "discrete", "values": [-1.0, 0.0, 1.0], "name": "torque", "units": ""}
    with RunWriter.create(path, task=task_meta, action_space=space, decision_model=model,
                          arrays=arrays, algorithm="myq", seed=seed, ensemble_size=members,
                          config={"lr": 1e-3}, state_dim=6, force=True) as run:
        for u in range(updates):
            if u:
                with torch.no_grad():
                    for q in nets:
                        for p in q.parameters():
                            p.add_(0.3 * torch.randn_like(p))
            run.add_update(weights(), step=10 * u, episode=u)
        run.add_evaluation(step=10 * updates, ret=-50.0, solved=False, episode=updates)
        run.flush()
    return path


def own_task_meta(steps: int = 30) -> dict:
    task = agents.tasks.get("gym-discrete", {"env_id": "Acrobot-v1", "evaluation_steps": steps})
    env = gym.make("Acrobot-v1")
    env.reset(seed=1)
    task.choose_grid(np.stack([env.step(0)[0] for _ in range(20)]).astype(np.float64))
    env.close()
    meta = json.loads(json.dumps(task.to_meta()))
    meta["id"] = "my-acrobot"  # a task id of the user's own: the env id is what counts
    meta["settings"] = {"kwargs": {}}
    return meta


@pytest.fixture(scope="module")
def acrobot(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("own")
    write_own_run(root / "acrobot-myq-e2-s0", own_task_meta(), members=2)
    write_own_run(root / "acrobot-myq-e3-s1", own_task_meta(), members=3, seed=1)
    return root


def test_an_own_task_id_on_a_gymnasium_env_is_simulated_and_drawn_with_its_map(acrobot):
    run = vol.open_run(acrobot / "acrobot-myq-e2-s0")
    assert run.task == "my-acrobot" and run.task_spec.env_id == "Acrobot-v1"
    assert ro.driver(run) == "environment"
    assert canvas_of(run).__name__ == "volatility.plots.canvases.gym_env"
    episode = ro.rollout(run, steps=8, frames=True)
    assert episode.attrs["env_id"] == "Acrobot-v1" and episode.sizes["time"] == 9
    # the episode is the env's own under the vote of the user's networks, from its seed
    env = gym.make("Acrobot-v1")
    observation, _ = env.reset(seed=int(episode.attrs["env_seed"]))
    for t in range(8):
        np.testing.assert_array_equal(episode["state"].values[t], observation)
        observation = env.step(int(episode["action_index"].values[t]))[0]
    env.close()
    frames = vol.movie_frames(run, steps=6)
    assert frames.shape[0] == 7 and frames.shape[1] % 16 == 0 and frames.shape[2] % 16 == 0
    assert not np.array_equal(frames[0], frames[-1])
    fixed = vol.movie_frames(run, steps=3, slice="fixed")
    assert fixed.shape[0] == 4
    # the map is over the angle grid: theta1 x theta1_dot, every state on the circle
    grid = vol.StateGrid.for_run(run)
    assert grid.names == ("theta1", "theta1_dot") and on_circle_error(grid) <= 2 * EPS32
    path = grid.project(episode["state"].values)
    np.testing.assert_allclose(path[:, 0], np.arctan2(episode["state"].values[:, 1],
                                                      episode["state"].values[:, 0]))
    # and its analysis maps draw on it
    ds = vol.analyze([run], window="all", progress=False, threads=1)
    assert set(ds["theta1"].dims) == {"theta1"} and ds.sizes["theta1"] == 64
    vol.plot_decision_changes(ds)


def test_an_env_registered_in_ones_own_process_is_made_and_one_unknown_is_named(acrobot,
                                                                                tmp_path):
    meta = own_task_meta()
    meta["env_id"] = "MyOwnAcrobot-v0"
    path = write_own_run(tmp_path / "mine-myq-e2-s0", meta)
    run = vol.open_run(path)
    with pytest.raises(RunError, match="MyOwnAcrobot-v0.*gymnasium.register") as caught:
        ro.rollout(run)
    assert "\n" not in str(caught.value)
    gym.register("MyOwnAcrobot-v0",
                 entry_point="gymnasium.envs.classic_control.acrobot:AcrobotEnv",
                 max_episode_steps=40)
    try:
        assert vol.movie_frames(run, steps=2).shape[0] == 3
    finally:
        del gym.envs.registry["MyOwnAcrobot-v0"]
    nowhere = own_task_meta()
    nowhere.pop("env_id")
    with pytest.raises(RunError, match="names no gymnasium environment"):
        ro.rollout(vol.open_run(write_own_run(tmp_path / "x-myq-e2-s0", nowhere)))
    # agents.record's task 'own' (an env it could not describe) is never made again
    marked = own_task_meta()
    marked["id"] = "own"
    with pytest.raises(RunError, match="its task is 'own'"):
        ro.rollout(vol.open_run(write_own_run(tmp_path / "own-myq-e2-s0", marked)))
    # an env whose actions are not the run's is refused, not stepped with the run's indices
    other = own_task_meta()
    other["env_id"] = "CartPole-v1"  # 2 actions against the run's 3
    with pytest.raises(RunError, match="other actions than the run's"):
        ro.rollout(vol.open_run(write_own_run(tmp_path / "cp-myq-e2-s0", other)))


def test_the_cli_draws_an_own_run_and_compares_decision_maps(acrobot, tmp_path, capsys):
    first, second = (str(acrobot / n) for n in ("acrobot-myq-e2-s0", "acrobot-myq-e3-s1"))
    out = tmp_path / "m.gif"
    assert main(["movie", first, "--steps", "3", "--out", str(out), "--no-progress"]) == 0
    printed = capsys.readouterr()
    assert f"wrote {out}: 4 frames" in printed.out and printed.err == ""
    code = main(["movie", first, "--compare", second, "--out", str(tmp_path / "x.gif"),
                 "--no-progress"])
    err = capsys.readouterr().err
    assert code == 2 and "--compare does not apply" in err and "--decisions" in err
    assert len(err.strip().splitlines()) == 1
    both = tmp_path / "d.gif"
    assert main(["movie", first, "--decisions", "--compare", second, "--window", "all",
                 "--out", str(both), "--no-progress", "--threads", "1"]) == 0
    assert "decision maps of acrobot-myq-e2-s0 updates 0-5" in capsys.readouterr().out


# --- the decisions movie's title --------------------------------------------------------------


def title_boxes(monkeypatch, **movie) -> list:
    """The window extents of the titles of the decisions movie's figure (at its first frame),
    and the figure's box."""
    seen = []
    animate = canvas_module.Blitter.animate

    def remember(self, artists):
        seen.append(self)
        animate(self, artists)

    monkeypatch.setattr(canvas_module.Blitter, "animate", remember)
    vol.movie_frames(**movie)
    figure = seen[-1].figure
    renderer = figure.canvas.get_renderer()
    titles = [t for t in figure.findobj(Text) if "during training" in t.get_text()]
    return [t.get_window_extent(renderer) for t in titles], figure.bbox


@pytest.mark.parametrize("which", ["swingup", "gym"])
def test_the_decisions_title_lies_inside_the_frame(which, crowd, acrobot, monkeypatch):
    run = crowd if which == "swingup" else vol.open_run(acrobot / "acrobot-myq-e2-s0")
    boxes, frame = title_boxes(monkeypatch, run=run, decisions=True, every=2, threads=1,
                               window="all")
    assert len(boxes) == 1
    box = boxes[0]
    assert frame.x0 <= box.x0 and box.x1 <= frame.x1 and frame.y0 <= box.y0 and \
        box.y1 <= frame.y1, (box, frame)


# --- box actions: a run of one's own on Pendulum-v1 -------------------------------------------


@pytest.fixture(scope="module")
def pendulum(tmp_path_factory) -> Path:
    """A tiny DDPG Pendulum run, its task id replaced by one of the user's own."""
    root = tmp_path_factory.mktemp("pendulum")
    config = DDPGConfig.preset("paper", ensemble_size=2, total_steps=400, warmup_steps=100,
                               probe_size=8, updates_per_episode=5, batch_size=8,
                               evaluation_every=1, checkpoint_every=5, hidden=(8, 8))
    train_ddpg(config, [0], root, settings={"env_id": "Pendulum-v1", "evaluation_steps": 25},
               flush_every=1, threads=1)
    path = next(root.glob("pendulum-v1-*"))
    meta = json.loads((path / "run.json").read_text())
    meta["task"]["id"] = "my-pendulum"
    (path / "run.json").write_text(json.dumps(meta))
    return path


def edit_last_evaluation(src: Path, dst: Path, change) -> Path:
    shutil.copytree(src, dst)
    lines = (dst / "evaluation.jsonl").read_text().splitlines()
    record = json.loads(lines[-1])
    change(record)
    lines[-1] = json.dumps(record)
    text = "".join(line + "\n" for line in lines)
    (dst / "evaluation.jsonl").write_text(text)
    meta = json.loads((dst / "run.json").read_text())
    meta["counts"]["evaluation_bytes"] = len(text.encode())
    (dst / "run.json").write_text(json.dumps(meta))
    return dst


def test_an_own_box_run_is_re_simulated_drawn_and_mapped_on_its_angle_grid(pendulum):
    run = vol.open_run(pendulum)
    assert run.task == "my-pendulum"
    assert canvas_of(run).__name__ == "volatility.plots.canvases.walker"
    with warnings.catch_warnings():
        warnings.simplefilter("error", ro.ResimulationWarning)
        episode = ro.rollout(run)
    assert episode.attrs["matches"] and episode.attrs["env_id"] == "Pendulum-v1"
    frames = vol.movie_frames(run, steps=4)
    assert frames.shape[0] == 4 and frames.dtype == np.uint8
    grid = vol.StateGrid.for_run(run)
    assert grid.names == ("theta", "theta_dot") and grid.fixed == {}
    assert on_circle_error(grid) <= 2 * EPS32
    maps = vol.policy_maps(run)
    assert maps["final_action"].sizes["theta"] == 64
    maps["final_action"].isel(action_dim=0).plot()
    # asked for a map, the episode is drawn beside the actor's torque over the angle grid
    assert canvas_of(run, mapped=True).__name__ == "volatility.plots.canvases.gym_env"
    info: dict = {}
    fixed = vol.movie_frames(run, steps=4, slice="fixed")
    following = vol.movie_frames(run, steps=4, grid="theta=-pi:pi:12,theta_dot=-8:8:10")
    assert fixed.shape == following.shape == (5, *frames.shape[1:])
    assert not np.array_equal(fixed[2], following[2]) and not np.array_equal(fixed[0], fixed[3])
    vol.movie(run, Path(run.path).parent / "m.gif", steps=2, slice="fixed", info=info)
    assert info["frames"] == 3 and info["episode"].attrs["matches"]


def test_a_box_run_without_evaluation_records_acts_from_its_last_kept_weights(pendulum,
                                                                             tmp_path):
    copy = tmp_path / pendulum.name
    shutil.copytree(pendulum, copy)
    (copy / "evaluation.jsonl").write_text("")
    meta = json.loads((copy / "run.json").read_text())
    meta["counts"].update(evaluations=0, evaluation_bytes=0)
    (copy / "run.json").write_text(json.dumps(meta))
    run = vol.open_run(copy)
    episode = ro.rollout(run)
    assert episode.attrs["evaluation"] == -1 and episode.attrs["matches"]
    assert run.has_weights([episode.attrs["update"]])
    assert episode.sizes["time"] - 1 == 25  # the task's evaluation length
    assert vol.movie_frames(run, steps=2).shape[0] == 2


def test_a_float32_return_reproduces_its_record_and_a_genuine_difference_warns(pendulum,
                                                                              tmp_path):
    run = vol.open_run(pendulum)
    episode = ro.rollout(run, warn=False)
    rewards = episode["reward"].values[1:]
    summed32 = float(np.sum(rewards.astype(np.float32), dtype=np.float32))
    exact = float(np.sum(rewards))
    assert summed32 != exact  # the record of an agent that sums in float32
    assert abs(summed32 - exact) > ro.RETURN_RTOL * abs(exact)  # the old rule warned here
    assert abs(summed32 - exact) <= ro.return_tolerance(rewards)

    def float32_return(record):
        record["return"] = summed32

    same = vol.open_run(edit_last_evaluation(pendulum, tmp_path / "same", float32_return))
    with warnings.catch_warnings():
        warnings.simplefilter("error", ro.ResimulationWarning)
        assert ro.rollout(same).attrs["matches"]

    def another_episode(record):
        record["return"] = exact + 0.05 * abs(exact) + 0.5

    other = vol.open_run(edit_last_evaluation(pendulum, tmp_path / "other", another_episode))
    with pytest.warns(ro.ResimulationWarning) as caught:
        assert not ro.rollout(other).attrs["matches"]
    message = str(caught[0].message)
    assert "\n" not in message and "they differ by" in message
    assert repr(exact) in message and repr(exact + 0.05 * abs(exact) + 0.5) in message
