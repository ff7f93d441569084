"""plots/features.py: Figure 10 of tiny real pixel runs: the frames the agent saw, the feature maps
of the stored weights, the frames chosen."""


import matplotlib

matplotlib.use("Agg")

import numpy as np  # noqa: E402
import pytest  # noqa: E402
import torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402
import xarray as xr  # noqa: E402

import agents.tasks  # noqa: E402
import volatility as vol  # noqa: E402
from volatility.plots.canvases import swingup as movie_module  # noqa: E402
from volatility.plots.features import rotating_time, seen_frames  # noqa: E402

PIXELS = "swingup-pixels"


@pytest.fixture(scope="module")
def crowd(pixel_runs):
    return vol.open_run(pixel_runs / "swingup-pixels-crowddqn-e3-s0")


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
