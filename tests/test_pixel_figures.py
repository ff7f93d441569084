"""Figures of pixel runs: 3 and 4b (`volatility plot`), 10 (`volatility features`), the movie's
input frames; the low-dimensional figures and movies stay as they were."""

import json
import os
import shutil
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import numpy as np  # noqa: E402
import pytest  # noqa: E402
import torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402
import xarray as xr  # noqa: E402
from conftest import train_tiny_runs  # noqa: E402

import agents.tasks  # noqa: E402
import volatility as vol  # noqa: E402
from agents.algorithms.crowddqn import CrowdDQNConfig  # noqa: E402
from agents.core.driver import train_pixels  # noqa: E402
from volatility.cli.main import main  # noqa: E402
from volatility.plots import training as tp  # noqa: E402
from volatility.plots.canvases import swingup as movie_module  # noqa: E402
from volatility.plots.features import enlarge, rotating_time, seen_frames  # noqa: E402
from volatility.report.figures import draw_training_figures, save_figures  # noqa: E402
from volatility.stats import curves as tc  # noqa: E402

SMALL_GRID = "theta=-pi:pi:8,theta_dot=-10:10:6"
PIXELS = "swingup-pixels"
TITLE = "cart-pole swing-up from pixels"


def tiny_config(**changes) -> CrowdDQNConfig:
    """A pixel crowd DQN run that trains in about a second: 4 episodes of 100 steps, 2 Adam
    updates each, 40-step evaluations, the pixel threshold of 1800 (nothing solves)."""
    settings = dict(total_steps=400, steps_per_episode=100, replays_per_episode=1, adam_steps=2,
                    batch_size=16, evaluation_every=1, evaluation_steps=40, checkpoint_every=1)
    return CrowdDQNConfig(**(settings | changes))


@pytest.fixture(scope="module")
def pixel_runs(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("pixels")
    for size in (1, 3):
        train_pixels(tiny_config(ensemble_size=size), [0], root, threads=1)
    return root


@pytest.fixture(scope="module")
def crowd(pixel_runs):
    return vol.open_run(pixel_runs / "swingup-pixels-crowddqn-e3-s0")


@pytest.fixture(scope="module")
def sparse(tmp_path_factory) -> Path:
    """A pixel run that keeps its weights every 3 updates (and at every flush)."""
    root = tmp_path_factory.mktemp("sparse")
    [path] = train_pixels(tiny_config(ensemble_size=1, checkpoint_every=3), [0], root,
                          threads=1, flush_every=100)
    return path


@pytest.fixture(scope="module")
def low_dim(tmp_path_factory) -> Path:
    return train_tiny_runs(tmp_path_factory.mktemp("low"), sizes=(1,), seeds=(0,))


# --- Figures 3 and 4b ---------------------------------------------------------------------------

# N_e = 1: seed 0 solves at 2e4, seed 1 at 4e4, seed 2 never; N_e = 3: seeds 0 and 1 at 1e4, 3e4.
RETURNS = {(1, 0): [0, 1900, 800, 1850], (1, 1): [100, 200, 300, 1800],
           (1, 2): [-100, 0, 500, 1000], (3, 0): [1800, 1800, 1900, 1900],
           (3, 1): [0, 1000, 1800, -500]}


def hand_made(root: Path, task: str, sizes=(1, 3)) -> Path:
    """Runs with only run.json and evaluation.jsonl (all that `plot` reads), of task ``task``."""
    for (size, seed), returns in RETURNS.items():
        if size not in sizes:
            continue
        run = root / f"{task}-e{size}-s{seed}"
        run.mkdir(parents=True)
        lines = "".join(json.dumps({"episode": i + 1, "step": 10_000 * (i + 1), "update": i,
                                    "return": r}) + "\n" for i, r in enumerate(returns))
        (run / "evaluation.jsonl").write_text(lines)
        (run / "run.json").write_text(json.dumps({
            "format": "crowd-volatility-run", "format_version": 1, "algorithm": "other",
            "task": task, "seed": seed, "ensemble_size": size, "status": "complete",
            "complete_updates": 1, "config": {"solved_threshold": 1800.0}, "network": {},
            "counts": {"evaluations": len(returns), "evaluation_bytes": len(lines.encode())}}))
    return root


def test_pixel_runs_plot_figures_3_and_4b_named_for_the_task(tmp_path, capsys):
    root = hand_made(tmp_path / "runs", PIXELS)
    assert main(["plot", str(root), "--out", str(tmp_path / "out"), "--no-progress",
                 "--smooth", "1"]) == 0
    printed = capsys.readouterr().out
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == [
        "fig3.png", "fig4b.png", "forgetting.md", "forgetting.png", "runs.png"]
    assert f"Figure 3 ({TITLE}): mean evaluation return" in printed
    assert f"Figure 4b ({TITLE}): fraction of runs solved" in printed
    curves = tc.evaluation_curves(root)
    assert curves.attrs["task"] == PIXELS
    ax = tp.plot_learning_curves(curves)
    assert ax.get_title().startswith(f"Fig. 3: {TITLE}\nmean evaluation return over runs")
    threshold = [line for line in ax.lines if "solved threshold" in line.get_label()]
    assert [tuple(line.get_ydata()) for line in threshold] == [(1800.0, 1800.0)]  # run.json's
    mean = next(line for line in ax.lines if line.get_label().startswith("N_e = 1 "))
    np.testing.assert_allclose(mean.get_ydata(), np.mean([RETURNS[(1, s)] for s in range(3)], 0))
    ax = tp.plot_solved_fraction(curves)
    assert ax.get_title().startswith(f"Fig. 4b: {TITLE}\nfraction of runs solved (an "
                                     "evaluation return >= 1800)")
    single, triple = (line.get_ydata().tolist() for line in ax.lines[:2])
    assert single == pytest.approx([0, 0, 1 / 3, 1 / 3, 2 / 3])  # step 0, then 1e4 .. 4e4
    assert triple == [0, 0.5, 0.5, 1.0, 1.0]


def test_low_dimensional_plot_files_are_what_they_were(tmp_path, capsys):
    root = hand_made(tmp_path / "runs", "swingup")
    assert main(["plot", str(root), "--out", str(tmp_path / "cli"), "--no-progress"]) == 0
    assert "Figure 1a: mean evaluation return" in capsys.readouterr().out
    direct = tmp_path / "direct"  # the drawing itself, without the command's task naming
    direct.mkdir()
    save_figures(draw_training_figures(root), direct)
    names = sorted(p.name for p in direct.iterdir())
    assert names == ["fig1a.png", "fig1b.png", "fig2.png", "forgetting.md", "forgetting.png"]
    assert sorted(p.name for p in (tmp_path / "cli").iterdir()) == names
    for name in names:
        assert (tmp_path / "cli" / name).read_bytes() == (direct / name).read_bytes(), name
    ax = tp.plot_learning_curves(root)
    assert ax.get_title() == "Fig. 1a: mean evaluation return over runs, 95% bootstrap band"
    assert tp.plot_solved_fraction(root).get_title() == (
        "Fig. 1b: fraction of runs solved (an evaluation return >= 1800) by each step")


def test_runs_of_two_tasks_are_refused_in_one_line(tmp_path, capsys):
    root = tmp_path / "runs"
    hand_made(root, "swingup", sizes=(1,))
    hand_made(root, PIXELS, sizes=(3,))
    assert main(["plot", str(root), "--out", str(tmp_path / "out"), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "several tasks (swingup, swingup-pixels)" in err
    assert not (tmp_path / "out").exists()


def test_plot_reads_real_pixel_runs_and_draws_their_threshold(pixel_runs, tmp_path, capsys):
    assert main(["plot", str(pixel_runs), "--out", str(tmp_path), "--no-progress"]) == 0
    assert (tmp_path / "fig3.png").read_bytes().startswith(b"\x89PNG")
    ax = tp.plot_learning_curves(pixel_runs)
    assert any(tuple(line.get_ydata()) == (1800.0, 1800.0) for line in ax.lines)


# --- the movie ----------------------------------------------------------------------------------


def test_the_frames_shown_are_the_frames_the_agent_saw():
    task = agents.tasks.get(PIXELS)
    seen_by_policy = []
    rng = np.random.default_rng(0)

    def policy(frames):
        seen_by_policy.append(frames.clone())
        return torch.tensor(rng.choice([-1.0, 0.0, 1.0], len(frames)), dtype=torch.float64)

    result = task.evaluate(policy, 1, 6, record_states=True)
    shown = seen_frames(task, result.states[:, 0].numpy())
    agent = torch.cat(seen_by_policy).numpy()
    assert shown.dtype == np.uint8 and shown.shape == (7, 2) + task.screen.shape
    np.testing.assert_array_equal(shown[:6], agent)
    np.testing.assert_array_equal(shown[0, 0], shown[0, 1])  # the start is its own previous
    np.testing.assert_array_equal(shown[1:, 0], shown[:-1, 1])  # previous = the last current


def positions(image: np.ndarray, block: np.ndarray) -> list[list[int]]:
    """Where ``block`` (grey) occurs exactly in the RGB ``image``, as (row, column)."""
    grey = (image[..., 0] == image[..., 1]) & (image[..., 1] == image[..., 2])
    levels = np.where(grey, image[..., 0].astype(int), -1)
    h, w = block.shape
    block = block.astype(int)
    rows, columns = np.indices((levels.shape[0] - h + 1, levels.shape[1] - w + 1))
    ok = np.ones(rows.shape, dtype=bool)
    for y, x in np.random.default_rng(0).integers(0, (h, w), size=(40, 2)):  # a cheap sieve
        ok &= levels[y:y + rows.shape[0], x:x + rows.shape[1]] == block[y, x]
    return [[int(r), int(c)] for r, c in zip(rows[ok], columns[ok])
            if np.array_equal(levels[r:r + h, c:c + w], block)]


def test_a_pixel_movie_shows_the_two_input_frames_enlarged_at_every_step(crowd):
    frames = vol.movie_frames(crowd, steps=3, window="all", slice="fixed", grid=SMALL_GRID,
                              threads=1)
    assert frames.shape[0] == 3 and frames.shape[1] % 16 == 0 and frames.shape[2] % 16 == 0
    assert frames.shape[1] > 640  # a row of input frames beneath the low-dimensional layout
    path = vol.trajectory(crowd, "last", 2)
    states = np.stack([path[v].values for v in crowd.state_variables], axis=-1)
    seen = seen_frames(movie_module.task_of(crowd), states)
    scale = 3  # 64 x 24 frames, two side by side in a 477-pixel panel
    spots = set()
    for t in range(3):
        for c in range(2):
            found = positions(frames[t], enlarge(seen[t, c], scale))
            assert found, f"frame {c} of time {t} is not in the movie"
            spots.add((c, *found[-1 if c else 0]))
    assert len({(c, y, x) for c, y, x in spots}) == 2  # the same two places at every step
    assert not np.array_equal(seen[1, 0], seen[1, 1])  # (a moving pole: the pair differs)


def test_the_movie_command_writes_a_pixel_movie(crowd, tmp_path, capsys):
    import imageio.v2 as imageio

    out = tmp_path / "m.mp4"
    assert main(["movie", str(crowd.path), "--steps", "2", "--window", "all", "--slice",
                 "fixed", "--grid", SMALL_GRID, "--out", str(out), "--no-progress"]) == 0
    assert "wrote" in capsys.readouterr().out
    frame = imageio.get_reader(out, format="FFMPEG").get_data(1)
    assert frame.shape[0] % 16 == 0 and frame.shape[1] % 16 == 0 and frame.shape[0] > 640


def test_a_low_dimensional_movie_draws_no_input_frames(low_dim, monkeypatch):
    def refuse(*_):
        raise AssertionError("a low-dimensional run has no input frames")

    monkeypatch.setattr(movie_module, "seen_frames", refuse)
    run = vol.open_run(low_dim / "swingup-crowdq-e1-s0")
    frames = vol.movie_frames(run, steps=2, window="all", slice="fixed", grid=SMALL_GRID,
                              threads=1)
    assert frames.shape == (2, 640, 672, 3)  # the layout of before


# --- Figure 10 ----------------------------------------------------------------------------------


def images(figure) -> dict[str, np.ndarray]:
    return {ax.get_title().split("\n")[0]: ax.images[0].get_array().data
            for ax in figure.axes if ax.images}


def test_feature_maps_are_the_relu_convolutions_of_the_stored_weights(crowd):
    figure = vol.plot_features(crowd, time=3)
    shown = images(figure)
    path = vol.trajectory(crowd, "last", 3)
    states = np.stack([path[v].values for v in crowd.state_variables], axis=-1)
    pair = seen_frames(movie_module.task_of(crowd), states)[3]
    np.testing.assert_array_equal(shown["input frame 1: previous state"], pair[0])
    np.testing.assert_array_equal(shown["input frame 2: state"], pair[1])
    stored = xr.open_zarr(crowd.path / "checkpoints.zarr").isel(update=-1)
    x = torch.from_numpy(pair[None].astype(np.float32)) / 255
    for layer, count in ((0, 20), (1, 40)):
        w = torch.from_numpy(stored[f"conv{layer}_w"].values)
        b = torch.from_numpy(stored[f"conv{layer}_b"].values)
        x = torch.relu(F.conv2d(x, w, b, stride=2))
        for feature in (0, count - 1):
            title = f"layer {layer + 1}, feature {feature + 1} of {count} "
            [key] = [k for k in shown if k.startswith(title)]
            np.testing.assert_allclose(shown[key], x[0, feature].numpy(), rtol=1e-5, atol=1e-6)
    assert figure.features_info["features"] == [[0, 19], [0, 39]]


def test_the_default_frames_are_where_the_pole_rotates_fastest(crowd):
    info = vol.plot_features(crowd).features_info
    theta_dot = vol.trajectory(crowd, "last", 200)["theta_dot"].values
    assert f"time step {rotating_time(theta_dot)} of the greedy rollout" in info["where"]
    assert rotating_time(np.array([0.0, 1.0, -3.0, 2.0])) == 2


def test_a_given_state_shows_its_own_frame_pair(crowd):
    state = [0.5, 0.0, 1.0, 2.0]
    shown = images(vol.plot_features(crowd, state=state, features=((1, 2), (3, 4))))
    pair = agents.tasks.get(PIXELS, dict(crowd.task_spec.settings)).render_observation(
        np.array([state]))[0]
    np.testing.assert_array_equal(shown["input frame 2: state"], pair[1])
    np.testing.assert_array_equal(shown["input frame 1: previous state"], pair[0])
    assert any(k.startswith("layer 2, feature 5 of 40") for k in shown)


def test_the_features_command_writes_figure_10(crowd, tmp_path, capsys):
    out = tmp_path / "fig10.png"
    assert main(["features", str(crowd.path), "--time", "2", "--update", "-2",
                 "--out", str(out)]) == 0
    assert out.read_bytes().startswith(b"\x89PNG")
    printed = capsys.readouterr().out
    assert printed.startswith(f"wrote {out}: update 7, time step 2")
    assert [p.name for p in tmp_path.iterdir()] == ["fig10.png"]  # no temporary file left


@pytest.mark.parametrize("extra, message", [
    (["--update", "99"], "update 99 is outside 0..8"),
    (["--update", "x"], "--update 'x': give last or an update index"),
    (["--time", "-1"], "--time must lie in 0..2000"),
    (["--features", "1,99", "1,40"], "layer 1 has features 0..19"),
    (["--features", "0,1", "1,40"], "features are numbered from 1"),
    (["--features", "1,20"], "features gives 1 layers but the network has 2"),
    (["--out", "{tmp}/fig10.txt"], "the file must end in .png, .pdf, .svg"),
    (["--out", "{tmp}/a-file/fig10.png"], "a-file exists and is not a folder"),
])
def test_features_refusals_are_one_line_and_write_nothing(crowd, tmp_path, capsys, extra,
                                                          message):
    (tmp_path / "a-file").write_text("not a folder")
    extra = [e.replace("{tmp}", str(tmp_path)) for e in extra]
    out = ["--out", str(tmp_path / "fig10.png")] if "--out" not in extra else []
    assert main(["features", str(crowd.path), *extra, *out]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert message in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a-file"]


def test_features_of_a_run_that_is_not_a_pixel_run_is_one_line(low_dim, tmp_path, capsys):
    assert main(["features", str(low_dim / "swingup-crowdq-e1-s0"), "--out",
                 str(tmp_path / "f.png")]) == 2
    err = capsys.readouterr().err
    assert "is not a pixel run: its decision model is 'mlp'" in err
    assert len(err.strip().splitlines()) == 1 and not list(tmp_path.iterdir())
    with pytest.raises(vol.RunError, match="is not a pixel run"):
        vol.plot_features(low_dim / "swingup-crowdq-e1-s0")


def test_an_update_without_weights_names_the_nearest_kept(sparse, capsys, tmp_path):
    run = vol.open_run(sparse)
    kept = run.weight_updates.tolist()
    missing = next(u for u in range(run.complete_updates) if u not in kept)
    assert main(["features", str(sparse), "--update", str(missing), "--out",
                 str(tmp_path / "f.png")]) == 2
    err = capsys.readouterr().err
    assert f"update {missing} of {run.name} has no weights" in err and "nearest are" in err
    figure = vol.plot_features(run, update="last", time=1)  # the last kept weights
    assert figure.features_info["update"] == kept[-1]


# --- the notebook -------------------------------------------------------------------------------


def test_the_pixel_notebook_is_saved_empty_and_runs(pixel_runs, tmp_path):
    nbformat = pytest.importorskip("nbformat")
    nbclient = pytest.importorskip("nbclient")
    pytest.importorskip("ipykernel")
    folder = Path(__file__).resolve().parents[1] / "notebooks"
    notebook = nbformat.read(folder / "03_pixels.ipynb", as_version=4)
    nbformat.validate(notebook)
    code = [c for c in notebook.cells if c.cell_type == "code"]
    assert code and all(not c.outputs and c.execution_count is None for c in code)
    assert "VOLATILITY_RUNS" in code[0].source
    runs = tmp_path / "runs"  # a copy: the notebook may write beside the runs
    shutil.copytree(pixel_runs, runs)
    client = nbclient.NotebookClient(notebook, timeout=120, kernel_name="python3",
                                     resources={"metadata": {"path": str(folder)}})
    client.execute(env={**os.environ, "VOLATILITY_RUNS": str(runs),
                        "VOLATILITY_MOVIE_STEPS": "2"})
    outputs = [o for c in notebook.cells if c.cell_type == "code" for o in c.outputs]
    pngs = [o for o in outputs if "image/png" in o.get("data", {})]
    assert len(pngs) >= 4  # Figures 3, 4b, 10 and the movie's stills
    text = "".join(o.get("text", "") for o in outputs)
    assert "task 'swingup-pixels'" in text and "(2, " in text
