"""agents.sb3.paper_cnn: SB3's DQN q_net with the paper's CNN has our crowd network's layers
(shapes, parameter count, feature width) on the 64 x 24 and 84 x 84 screens."""

from __future__ import annotations

import numpy as np
import pytest
import torch

sb3 = pytest.importorskip("stable_baselines3")

from gymnasium import spaces  # noqa: E402

from agents.core.convnets import ConvCrowd  # noqa: E402
from agents.sb3.paper_cnn import PaperCNN, paper_policy_kwargs  # noqa: E402

SCREENS = {"64x24": (2, 24, 64), "84x84": (2, 84, 84)}


@pytest.mark.parametrize("screen", list(SCREENS))
def test_extractor_is_our_trunk(screen):
    frames = SCREENS[screen]
    space = spaces.Box(0, 255, shape=frames, dtype=np.uint8)
    ours = ConvCrowd(1, 3, frames)
    extractor = PaperCNN(space)
    assert extractor.features_dim == ours.features
    convs = [m for m in extractor.cnn if isinstance(m, torch.nn.Conv2d)]
    assert [type(m).__name__ for m in extractor.cnn] == ["Conv2d", "ReLU", "Conv2d", "ReLU",
                                                         "Flatten"]
    for i, conv in enumerate(convs):
        state = ours.state_dict()
        assert tuple(conv.weight.shape) == tuple(state[f"conv{i}_w"].shape)
        assert tuple(conv.bias.shape) == tuple(state[f"conv{i}_b"].shape)
        assert conv.stride == (ours.strides[i],) * 2 and conv.padding == (0, 0)
    x = torch.randint(0, 256, (5, *frames), dtype=torch.uint8).float() / 255
    assert tuple(extractor(x).shape) == (5, ours.features)
    # With our weights it computes our trunk.
    with torch.no_grad():
        for i, conv in enumerate(convs):
            conv.weight.copy_(ours.state_dict()[f"conv{i}_w"])
            conv.bias.copy_(ours.state_dict()[f"conv{i}_b"])
        torch.testing.assert_close(extractor(x), ours.trunk(x))


@pytest.mark.parametrize("screen", list(SCREENS))
def test_dqn_q_net_has_our_parameters(screen):
    from stable_baselines3.dqn.policies import CnnPolicy

    frames = SCREENS[screen]
    space = spaces.Box(0, 255, shape=frames, dtype=np.uint8)
    policy = CnnPolicy(space, spaces.Discrete(3), lambda _: 1e-3,
                       **paper_policy_kwargs())
    q_net = policy.q_net
    ours = ConvCrowd(1, 3, frames)
    count = sum(p.numel() for p in q_net.parameters())
    assert count == sum(p.numel() for p in ours.params)
    linears = [m for m in q_net.q_net if isinstance(m, torch.nn.Linear)]
    state = ours.state_dict()
    for linear, name in zip(linears, ("fc0", "fc1", "out"), strict=True):
        assert tuple(linear.weight.T.shape) == tuple(state[f"{name}_w"].shape[1:])
    assert [type(m).__name__ for m in q_net.q_net] == ["Linear", "Tanh", "Linear", "Tanh",
                                                       "Linear"]
    obs = torch.randint(0, 256, (4, *frames), dtype=torch.uint8)
    assert tuple(q_net(obs).shape) == (4, 3)
