"""A pixel run's slices (a movie that follows the agent): the trunk once per update, the frames
rendered once, and the same decisions as the general evaluation per network."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import volatility as vol
import volatility.stats.slices as slices
from volatility.data.grid import StateGrid
from volatility.data.windows import select_window, with_weights
from volatility.stats.slices import (
    ensemble_decisions_at,
    slice_change_counts,
    slice_change_fraction,
    update_decisions_at,
)

GRID = "theta=-pi:pi:9,theta_dot=-10:10:7"


@pytest.fixture(scope="module")
def pixel_run(tmp_path_factory):
    try:
        from agents.algorithms.crowddqn import CrowdDQNConfig
        from agents.core.driver import train_pixels
    except ImportError as error:
        pytest.skip(f"the pixel learner is not there ({error})")
    config = CrowdDQNConfig(ensemble_size=3, total_steps=80, steps_per_episode=40,
                            replays_per_episode=2, adam_steps=2, batch_size=8,
                            evaluation_every=1, evaluation_steps=20, checkpoint_every=1)
    return train_pixels(config, [0], tmp_path_factory.mktemp("pixels"), threads=1)[0]


def _setting(path):
    run = vol.open_run(path)
    grid = StateGrid.parse(GRID, None, run.state_variables)
    states = np.array([[0.0, 0.0, np.pi, 0.0], [0.3, -0.7, 2.5, -1.2], [-1.1, 1.5, -0.4, 3.0]])
    index = with_weights(run, select_window(run, "all", 0), "all")
    return run, grid, states, index


def _slice_states(run, grid, states):
    cols = [run.state_variables.index(v) for v in run.state_variables if v not in grid.names]
    flat = np.repeat(grid.states()[None], len(states), axis=0)
    flat[..., cols] = states[:, None, None, cols]
    return torch.tensor(flat.reshape(-1, states.shape[1]), dtype=torch.float32)


def _general_counts(run, grid, states, index):
    """Decision changes the general way: every update's networks through ``values``."""
    flat = _slice_states(run, grid, states)
    n2, n1 = grid.shape
    decisions = np.concatenate([ensemble_decisions_at(run, run.parameters(index[i:i + 2]), flat)
                                for i in range(0, len(index), 2)])
    decisions = decisions.reshape(len(index), len(states), n2, n1)
    return (decisions[1:] != decisions[:-1]).sum(0).astype(np.int32)


def test_per_update_evaluation_gives_the_general_paths_q_and_decisions(pixel_run):
    run, grid, states, index = _setting(pixel_run)
    assert run.decision_model.kind == "cnn" and len(index) >= 3
    flat = _slice_states(run, grid, states)
    chunk = index[:3]
    stored = run.parameters(chunk, broadcast=False)
    q = run.decision_model.update_values(stored, flat)
    broadcast = run.parameters(chunk)
    networks = [p.reshape(-1, *p.shape[2:]) for p in broadcast]
    assert torch.equal(q, run.decision_model.values(networks, flat).view(q.shape))
    fast = update_decisions_at(run, stored, flat)
    assert fast.shape == (3, len(flat))
    assert np.array_equal(fast, ensemble_decisions_at(run, broadcast, flat))


def test_slice_changes_equal_the_general_path_bit_for_bit(pixel_run, monkeypatch):
    run, grid, states, index = _setting(pixel_run)
    expected = _general_counts(run, grid, states, index)
    assert expected.any()  # the decisions do change, so the comparison means something
    run = vol.open_run(pixel_run)  # a fresh model, nothing rendered yet
    model = run.decision_model
    renders = []
    render = type(model).render
    monkeypatch.setattr(type(model), "render",
                        lambda self, s: renders.append(len(s)) or render(self, s))

    def general(*args, **kwargs):
        raise AssertionError("a cnn's slices go through update_values, not values")

    monkeypatch.setattr(model, "values", general)
    monkeypatch.setattr(slices, "CHUNK_BYTES", 1)  # one update per chunk: many chunks
    counts = slice_change_counts(run, grid, states, index, threads=1)
    assert np.array_equal(counts, expected)
    assert renders == [len(states) * grid.shape[0] * grid.shape[1]]  # rendered once
    # Beyond RENDER_BYTES the frames go in groups, each rendered per chunk: the same counts.
    renders.clear()
    monkeypatch.setattr(slices, "RENDER_BYTES", model.frame_bytes * grid.shape[0] * grid.shape[1])
    assert np.array_equal(slice_change_counts(run, grid, states, index, threads=1), expected)
    assert renders == [grid.shape[0] * grid.shape[1]] * (len(states) * len(index))
    # And the public function: the fraction of the window's pairs.
    fraction = slice_change_fraction(run, states, GRID, "all", min_step=0, threads=1)
    np.testing.assert_array_equal(fraction.values, expected / (len(index) - 1))


def test_the_trunk_runs_once_per_chunk_of_updates(pixel_run, monkeypatch):
    run, grid, states, index = _setting(pixel_run)
    calls = []
    conv2d = torch.nn.functional.conv2d
    monkeypatch.setattr(torch.nn.functional, "conv2d",
                        lambda *a, **k: calls.append(a[1].shape[0]) or conv2d(*a, **k))
    slice_change_counts(run, grid, states, index, threads=1)
    # Two layers, each once for all the window's updates (one chunk, one block here): the
    # first with every update's filters side by side, never once per member.
    first = run.parameters(index[:1], broadcast=False)[0].shape[1]
    assert calls[0] == len(index) * first and len(calls) == 2


def test_kept_frames_are_let_go_after_a_large_computation(pixel_run, monkeypatch):
    import volatility.data.models.cnn as cnn

    run, grid, states, _ = _setting(pixel_run)
    model = run.decision_model
    flat = _slice_states(run, grid, states)
    monkeypatch.setattr(cnn, "FRAME_CACHE_BYTES", 0)  # too large to keep beyond the block
    renders = []
    render = type(model).render
    monkeypatch.setattr(type(model), "render",
                        lambda self, s: renders.append(len(s)) or render(self, s))
    with model.keep_frames(flat) as frames:
        assert frames.shape == (len(flat), 2, *frames.shape[2:]) and frames.dtype == torch.uint8
        assert model.frames(flat) is frames and model.frames(flat.clone()) is frames
    assert len(renders) == 1
    assert torch.equal(model.frames(flat), frames) and len(renders) == 2
