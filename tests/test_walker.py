"""`volatility movie` of a box-action (DDPG) run, volatility/plots/canvases/walker.py: an
evaluation episode re-simulated from its checkpoint by the rollout (it must reproduce the
record), the walker beside its action and critic-spread traces."""

import json
import shutil
import warnings
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import gymnasium as gym  # noqa: E402
import imageio.v2 as imageio  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
import torch  # noqa: E402

import volatility as vol  # noqa: E402
from agents.algorithms.ddpg import DDPGConfig  # noqa: E402
from agents.core.driver import train_ddpg  # noqa: E402
from volatility.cli.main import main  # noqa: E402
from volatility.plots.canvas import GYM_SIZE  # noqa: E402
from volatility.stats.rollout import ResimulationWarning, rollout  # noqa: E402

torch.set_num_threads(1)

# Short walker episodes; an evaluation after every episode, of the update that ends it (a
# checkpoint row: checkpoint_every = updates_per_episode).
SETTINGS = {"evaluation_steps": 60, "exploration_cap": 100}


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("walker")
    for size in (1, 3):
        config = DDPGConfig.preset("paper", ensemble_size=size, total_steps=600, warmup_steps=150,
                            probe_size=16, updates_per_episode=5, batch_size=8,
                            evaluation_every=1, checkpoint_every=5, hidden=(16, 12))
        train_ddpg(config, [0], root, settings=SETTINGS, flush_every=2, threads=1)
    return root


@pytest.fixture(scope="module")
def crowd(runs):
    return vol.open_run(runs / "bipedalwalker-v3-ddpg-e3-s0")


def records(run) -> list[dict]:
    return [json.loads(line) for line in (run.path / "evaluation.jsonl").read_text().splitlines()]


def test_the_re_simulation_reproduces_every_evaluation_record(crowd, runs):
    evaluations = records(crowd)
    assert len(evaluations) >= 4 and evaluations[-1]["update"] > 0
    for index, record in enumerate(evaluations):
        with warnings.catch_warnings():
            warnings.simplefilter("error", ResimulationWarning)
            episode = rollout(crowd, evaluation=index)
        assert episode.attrs["matches"] and episode.attrs["mismatch"] == ""
        assert episode.attrs["return"] == record["return"]  # bit for bit, on the CPU
        assert episode.sizes["time"] == record["length"] + 1  # the last state too
        np.testing.assert_allclose(np.round(episode["reward"].values[1:], 6), record["rewards"],
                                   atol=1e-9)
    last = rollout(crowd)  # the default: the last evaluation
    assert last.attrs["evaluation"] == len(evaluations) - 1
    assert last.attrs["update"] == evaluations[-1]["update"]
    # the critic spread is the spread of the decision model's critics at the states visited
    q = crowd.network(last.attrs["update"])(last["state"].values)
    np.testing.assert_allclose(last["critic_spread"].values, q.std(0), rtol=1e-5, atol=1e-7)
    assert last.sizes["member"] == 3 and list(last["action_dim"].values) == [
        "hip1", "knee1", "hip2", "knee2"]
    single = rollout(runs / "bipedalwalker-v3-ddpg-e1-s0")
    assert single.attrs["matches"] and not single["critic_spread"].values.any()


def test_a_record_the_re_simulation_misses_is_warned_about_in_one_line(crowd, tmp_path,
                                                                      capsys):
    copy = tmp_path / crowd.name
    shutil.copytree(crowd.path, copy)
    lines = (copy / "evaluation.jsonl").read_text().splitlines()
    last = json.loads(lines[-1])
    last["return"] += 1.0
    last["rewards"][3] += 1.0
    lines[-1] = json.dumps(last)
    text = "".join(line + "\n" for line in lines)
    (copy / "evaluation.jsonl").write_text(text)
    meta = json.loads((copy / "run.json").read_text())
    meta["counts"]["evaluation_bytes"] = len(text.encode())
    (copy / "run.json").write_text(json.dumps(meta))
    with pytest.warns(ResimulationWarning) as caught:
        episode = rollout(copy)
    message = str(caught[0].message)
    assert not episode.attrs["matches"] and "\n" not in message
    assert "does not reproduce its record" in message and "first differ at step 3" in message
    assert main(["movie", str(copy), "--steps", "2", "--out", str(tmp_path / "m.gif"),
                 "--no-progress"]) == 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("warning: ") and "does not reproduce" in err[0]


def test_frames_show_the_walker_beside_the_traces(crowd):
    frames = vol.movie_frames(crowd, steps=7, every=3)  # time steps 0, 3, 6
    assert frames.shape == (3, *GYM_SIZE[::-1], 3) and frames.dtype == np.uint8
    assert frames.shape[1] % 16 == 0 and frames.shape[2] % 16 == 0
    # the walker is the environment's own picture, pixel for pixel, at the re-simulated state
    episode = rollout(crowd)
    env = gym.make("BipedalWalker-v3", render_mode="rgb_array", max_episode_steps=60)
    env.reset(seed=episode.attrs["env_seed"])
    env.render()  # as the movie did for its first frame (the lidar drawn turns per render)
    for t in range(3):
        env.step(episode["action"].values[t])
    picture = env.render()
    env.close()
    h, w = picture.shape[:2]
    found = [(y, x) for y in range(0, 80) for x in range(0, 40)
             if np.array_equal(frames[1, y:y + h, x:x + w], picture)]
    assert len(found) == 1
    assert not np.array_equal(frames[0], frames[1])  # the cursor and the walker moved
    small = vol.movie_frames(crowd, steps=2, width=810)
    assert small.shape == (2, 320, 816, 3)  # rounded to multiples of 16


def test_volatility_movie_of_a_ddpg_run(crowd, tmp_path, capsys):
    out = tmp_path / "walker.mp4"
    evaluations = records(crowd)
    update = evaluations[-2]["update"]
    assert main(["movie", str(crowd.path), "--update", str(update), "--steps", "10",
                 "--every", "2", "--out", str(out), "--no-progress"]) == 0
    printed = capsys.readouterr()
    assert printed.err == ""
    assert f"wrote {out}: 5 frames at 25 fps, mp4" in printed.out
    assert f"evaluation {len(evaluations) - 2} (episode {evaluations[-2]['episode']}, update " \
           f"{update}" in printed.out
    reader = imageio.get_reader(out)
    frames = [f for f in reader]
    reader.close()
    assert len(frames) == 5 and frames[0].shape == (480, 1216, 3)
    for argv, message in (
            (["--compare", str(crowd.path)], "--compare does not apply to the movie of"),
            (["--evaluation", "99"], f"has {len(evaluations)} evaluation records"),
            (["--update", "3"], "has no evaluation of update 3"),
            (["--evaluation", "0", "--update", str(update)], "give --evaluation or --update")):
        assert main(["movie", str(crowd.path), "--out", str(tmp_path / "x.mp4"), *argv]) == 2
        err = capsys.readouterr().err
        assert message in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "x.mp4").exists()
    with pytest.raises(SystemExit):
        main(["movie", "--help"])
    assert "--evaluation INDEX" in capsys.readouterr().out
