"""The pixel crowd DQN: shared trunk and stacked heads, replay of physical states rendered at
sample time, decision records on the probe grid, exact resume, and the CLI."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys

import numpy as np
import pytest
import torch
import zarr

import agents.tasks
from agents.algorithms.crowddqn import CrowdDQN, CrowdDQNConfig, probe_grid
from agents.algorithms.crowdq import vote
from agents.core.convnets import ConvCrowd, conv_output_shape
from agents.core.driver import train_pixels

SMALL = CrowdDQNConfig(ensemble_size=3, total_steps=120, steps_per_episode=40,
                       replays_per_episode=2, adam_steps=2, batch_size=8, evaluation_every=2,
                       evaluation_steps=30, checkpoint_every=3)


def small_task():
    return agents.tasks.get("swingup-pixels")


def test_stacked_heads_equal_a_loop_over_members():
    gen = torch.Generator().manual_seed(1)
    net = ConvCrowd(4, 3, (2, 24, 64), generator=gen)
    frames = torch.randint(0, 256, (4, 5, 2, 24, 64), dtype=torch.uint8)
    together = net.q_members(frames)
    for m in range(4):
        features = net.trunk(frames[m])
        z = features
        head = net.params[4:]
        for i in range(3):
            z = z @ head[2 * i][m] + head[2 * i + 1][m]
            if i < 2:
                z = torch.tanh(z)
        torch.testing.assert_close(together[m], z, rtol=1e-5, atol=1e-6)
    # The same samples for every member: q_all broadcasts them.
    torch.testing.assert_close(net.q_all(frames[0])[2], net.q_members(frames[:1].expand(
        4, *frames.shape[1:]))[2], rtol=1e-5, atol=1e-6)


def test_trunk_gradient_is_the_sum_of_the_members_gradients():
    net = ConvCrowd(3, 3, (2, 24, 64), generator=torch.Generator().manual_seed(2))
    frames = torch.randint(0, 256, (3, 4, 2, 24, 64), dtype=torch.uint8)
    net.q_members(frames).square().sum().backward()
    together = net.params[0].grad.clone()
    summed = torch.zeros_like(together)
    for m in range(3):
        net.params[0].grad = None
        q = net.q_members(frames)
        q[m].square().sum().backward()
        summed += net.params[0].grad
    torch.testing.assert_close(together, summed, rtol=1e-4, atol=1e-6)


def test_network_shapes_follow_the_paper():
    assert conv_output_shape(24, 64) == (40, 4, 14)
    assert conv_output_shape(84, 84) == (40, 19, 19)
    net = ConvCrowd(2, 3, (2, 84, 84))
    shapes = {n: tuple(p.shape) for n, p in zip(net.names, net.params)}
    assert shapes["conv0_w"] == (20, 2, 6, 6) and shapes["conv1_w"] == (40, 20, 4, 4)
    assert shapes["fc0_w"] == (2, 40 * 19 * 19, 100) and shapes["fc1_w"] == (2, 100, 20)
    assert shapes["out_w"] == (2, 20, 3)
    with pytest.raises(ValueError, match="too small"):
        conv_output_shape(10, 64)


def test_members_are_initialised_independently_and_reproducibly():
    a = ConvCrowd(3, 3, (2, 24, 64), generator=torch.Generator().manual_seed(5))
    b = ConvCrowd(5, 3, (2, 24, 64), generator=torch.Generator().manual_seed(5))
    # A member's head does not depend on how many members follow it.
    for name, pa, pb in zip(a.names, a.params, b.params):
        torch.testing.assert_close(pa, pb[:3] if name not in a.shared else pb, rtol=0, atol=0)
    assert not torch.equal(a.params[4][0], a.params[4][1])


def test_replay_keeps_states_and_renders_the_sampled_frame_pairs():
    task = small_task()
    learner = CrowdDQN(SMALL, [0], task=task)
    learner.run_episode()
    stored = learner.replay.arrays()
    assert stored["state"].shape == (1, 40, 4)  # physical states, not frames
    # The frame pair of a stored transition is (its previous state's frame, its own).
    rng_state = learner.sample_rngs[0].bit_generator.state
    batch = learner._sample()
    learner.sample_rngs[0].bit_generator.state = rng_state
    index = learner.sample_rngs[0].integers(0, 40, size=(3, 8))
    m, b = 1, 2
    i = int(index[m, b])
    state = stored["state"][0, i].to(torch.float64)[None]
    previous = stored["state"][0, max(i - 1, 0)].to(torch.float64)[None]
    nxt = stored["next_state"][0, i].to(torch.float64)[None]
    assert torch.equal(batch["frames"][0, m, b], task.observe(previous, state)[0])
    assert torch.equal(batch["next_frames"][0, m, b], task.observe(state, nxt)[0])
    # Consecutive stored transitions chain: each next state is the following state.
    torch.testing.assert_close(stored["next_state"][0, :-1], stored["state"][0, 1:])


def test_decision_records_are_the_greedy_actions_and_the_vote_on_the_probe_grid():
    task = small_task()
    learner = CrowdDQN(dataclasses.replace(SMALL, record_q=True), [0, 1], task=task)
    record = learner.decision_record()
    probe, meta = probe_grid(task)
    assert record["greedy"].shape == (2, 3, len(probe)) and record["greedy"].dtype == torch.int8
    n1 = meta["axes"]["theta"][2]
    assert probe[1, 2] - probe[0, 2] > 0 and probe[n1, 3] > probe[0, 3]  # theta fastest
    frames = task.observe(task.previous_states(torch.from_numpy(probe).double()),
                          torch.from_numpy(probe).double())
    q = learner.nets[1].q_all(frames).detach()  # [M, P, A]
    assert torch.equal(record["greedy"][1], q.argmax(-1).to(torch.int8))
    assert torch.equal(record["decision"][1], vote(q.transpose(0, 1)).to(torch.int8))
    torch.testing.assert_close(record["q"][1].float(), q.transpose(-1, -2), rtol=2e-3, atol=2e-3)


def _arrays(path, store):
    group = zarr.open_group(str(path / store), mode="r")
    return {k: np.asarray(v[:]) for k, v in group.arrays()}


def test_resume_after_a_stop_is_bit_identical(tmp_path):
    whole = train_pixels(SMALL, [0, 1], tmp_path / "whole", threads=1, flush_every=1)
    train_pixels(SMALL, [0, 1], tmp_path / "split", threads=1, flush_every=1,
                 stop_after_episodes=1)
    part = json.loads((tmp_path / "split" / whole[0].name / "run.json").read_text())
    assert part["status"] == "running"
    split = train_pixels(SMALL, [0, 1], tmp_path / "split", threads=1, flush_every=1,
                         resume=True)
    for a, b in zip(whole, split):
        for store in ("checkpoints.zarr", "decisions.zarr", "replay.zarr"):
            left, right = _arrays(a, store), _arrays(b, store)
            assert left.keys() == right.keys()
            for name in left:
                assert np.array_equal(left[name], right[name]), (store, name)
        assert (a / "evaluation.jsonl").read_text() == (b / "evaluation.jsonl").read_text()


def test_a_seed_trains_the_same_alone_or_beside_others(tmp_path):
    config = dataclasses.replace(SMALL, total_steps=40, evaluation_every=1)
    alone = train_pixels(config, [1], tmp_path / "alone", threads=1)
    group = train_pixels(config, [0, 1], tmp_path / "group", threads=1)
    a, b = _arrays(alone[0], "checkpoints.zarr"), _arrays(group[1], "checkpoints.zarr")
    for name in a:
        assert np.array_equal(a[name], b[name]), name
    assert np.array_equal(_arrays(alone[0], "decisions.zarr")["greedy"],
                          _arrays(group[1], "decisions.zarr")["greedy"])


def test_run_json_declares_a_cnn_model_and_records_on_a_grid(tmp_path):
    config = dataclasses.replace(SMALL, total_steps=40)
    path = train_pixels(config, [0], tmp_path)[0]
    meta = json.loads((path / "run.json").read_text())
    assert path.name == "swingup-pixels-crowddqn-e3-s0"
    assert meta["task"]["id"] == "swingup-pixels"
    assert meta["task"]["settings"]["force"] == 0.2
    model = meta["decision_model"]
    assert model["kind"] == "cnn" and model["shared"] == ["conv0_w", "conv0_b", "conv1_w",
                                                          "conv1_b"]
    records = meta["decision_records"]
    assert records["records"] == ["greedy", "decision"]
    assert set(records["grid"]["axes"]) == {"theta", "theta_dot"}
    # Weights every 3 updates and after the episode's last (4 updates): rows 0, 3, 4.
    kept = _arrays(path, "checkpoints.zarr")["update"]
    assert kept.tolist() == [0, 3, 4]
    decisions = _arrays(path, "decisions.zarr")
    assert decisions["update"].tolist() == list(range(5))
    assert meta["counts"]["updates"] == 5


def test_the_trained_weights_move_and_the_td_error_is_recorded(tmp_path):
    config = dataclasses.replace(SMALL, total_steps=80, evaluation_every=1)
    path = train_pixels(config, [0], tmp_path)[0]
    weights = _arrays(path, "checkpoints.zarr")
    assert not np.array_equal(weights["fc0_w"][0], weights["fc0_w"][-1])
    assert not np.array_equal(weights["conv0_w"][0], weights["conv0_w"][-1])
    assert np.abs(weights["adam_v_conv0_w"][-1]).sum() > 0
    lines = [json.loads(x) for x in (path / "training.jsonl").read_text().splitlines()]
    assert all(np.isfinite(line["td_error"]) for line in lines)
    assert set(lines[0]["seconds"]) == {"act", "render", "update", "record", "evaluate"}


def _cli(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "volatility", *args], capture_output=True,
                          text=True, cwd=cwd)


def test_cli_trains_pixel_runs_and_refuses_other_tasks_options(tmp_path):
    out = tmp_path / "pixels"
    done = _cli("train", "swingup-pixels", "--ensemble-size", "1", "2", "--seeds", "0",
                "--steps", "40", "--steps-per-episode", "40", "--batch-size", "4",
                "--adam-steps", "1", "--replays-per-episode", "1", "--checkpoint-every", "2",
                "--out", str(out), "--no-progress", "--threads", "1")
    assert done.returncode == 0, done.stderr
    assert sorted(p.name for p in out.iterdir()) == ["swingup-pixels-crowddqn-e1-s0",
                                                     "swingup-pixels-crowddqn-e2-s0"]
    checked = _cli("check", str(out))
    assert checked.returncode == 0 and "2 runs: 2 complete" in checked.stdout, checked.stdout
    # The same volatility commands analyse them, under the paper's pixel figure numbers.
    analysed = _cli("analyze", str(out), "--window", "all", "--no-progress")
    assert analysed.returncode == 0, analysed.stderr
    for name in ("fig3.png", "fig4b.png", "fig6d.png", "fig7b.png", "volatility.nc"):
        assert (out / "analysis" / name).is_file(), name
    assert not (out / "analysis" / "fig1a.png").exists()
    page = (out / "analysis" / "index.html").read_text()
    assert "volatility train swingup-pixels" in page and "fig3.png" in page
    wrong = _cli("train", "swingup-pixels", "--scg-iterations", "5", "--out", str(out))
    assert wrong.returncode == 2 and "--scg-iterations does not apply to swingup-pixels" in \
        wrong.stderr and "Traceback" not in wrong.stderr
    screen = _cli("train", "swingup-pixels", "--screen", "64by24", "--out", str(out))
    assert screen.returncode == 2 and "WIDTHxHEIGHT" in screen.stderr
    again = _cli("train", "swingup-pixels", "--ensemble-size", "1", "--seeds", "0", "--steps",
                 "40", "--out", str(out))
    assert again.returncode == 2 and "--force" in again.stderr and "Traceback" not in again.stderr


def test_large_batches_go_through_the_trunk_in_chunks_with_the_same_numbers():
    from agents.core import convnets

    net = ConvCrowd(1, 3, (2, 24, 64), generator=torch.Generator().manual_seed(3))
    frames = torch.randint(0, 256, (convnets.TRUNK_CHUNK + 37, 2, 24, 64), dtype=torch.uint8)
    x = frames.float() * convnets.PIXEL_SCALE
    for i in range(2):
        x = torch.relu(torch.nn.functional.conv2d(x, net.params[2 * i], net.params[2 * i + 1],
                                                  stride=2))
    torch.testing.assert_close(net.trunk(frames), x.flatten(1), rtol=1e-5, atol=1e-6)


PIXEL_CLI = ["train", "swingup-pixels", "--ensemble-size", "2", "--seeds", "0-1", "--steps",
             "200", "--steps-per-episode", "40", "--batch-size", "8", "--adam-steps", "2",
             "--replays-per-episode", "1", "--checkpoint-every", "3", "--flush-every", "1",
             "--threads", "1", "--no-progress"]


def test_kill_9_then_resume_is_bit_identical(tmp_path):
    """A real SIGKILL of a pixel training subprocess after its second flush, then --resume."""
    import os
    import signal
    import time

    out = tmp_path / "killed"
    code = "import sys; from volatility.cli.main import main; sys.exit(main(sys.argv[1:]))"
    proc = subprocess.Popen([sys.executable, "-c", code, *PIXEL_CLI, "--out", str(out)],
                            env={**os.environ, "PYTHONUNBUFFERED": "1"})
    meta_path = out / "swingup-pixels-crowddqn-e2-s0" / "run.json"
    deadline = time.time() + 120
    while time.time() < deadline:
        try:
            if json.loads(meta_path.read_text())["counts"]["flushes"] >= 2:
                break
        except (OSError, ValueError, KeyError):
            pass
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert json.loads(meta_path.read_text())["status"] == "running"
    assert _cli(*PIXEL_CLI, "--out", str(out), "--resume").returncode == 0
    assert _cli(*PIXEL_CLI, "--out", str(tmp_path / "straight")).returncode == 0
    for seed in (0, 1):
        name = f"swingup-pixels-crowddqn-e2-s{seed}"
        for store in ("checkpoints.zarr", "decisions.zarr", "replay.zarr"):
            left, right = _arrays(out / name, store), _arrays(tmp_path / "straight" / name, store)
            assert left.keys() == right.keys()
            assert all(np.array_equal(left[k], right[k]) for k in left), (name, store)
        assert json.loads((out / name / "run.json").read_text())["status"] == "complete"
