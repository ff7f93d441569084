"""The paper's pixel network as a Stable-Baselines3 features extractor, so SB3 can train it.

:class:`PaperCNN` is the trunk of :class:`agents.core.convnets.ConvCrowd` as an SB3
``BaseFeaturesExtractor``: convolution 20 features 6x6 stride 2, ReLU, convolution 40 features
4x4 stride 2, ReLU (no padding, no batch norm), flattened; its ``features_dim`` is the trunk's
feature width (2240 on the 64 x 24 screen, 14 440 on 84 x 84). SB3's ``q_net`` after it is our
head when ``net_arch=[100, 20]`` and ``activation_fn=nn.Tanh`` (fully connected 100 and 20 tanh
units, one linear output per action): :func:`paper_policy_kwargs` gives those ``policy_kwargs``::

    from stable_baselines3 import DQN
    from agents.sb3.paper_cnn import paper_policy_kwargs

    model = DQN("CnnPolicy", "agents:CartPoleSwingUpPixels-v0", batch_size=128,
                policy_kwargs=paper_policy_kwargs())

The layers, activations and parameter shapes are ours (a test checks them on both screens);
the initial weights follow the same scheme, torch's default for ``Conv2d`` and ``Linear``
(weights and biases uniform in +-1/sqrt(fan_in)), drawn from SB3's seed instead of our
generator, so the numbers differ. SB3 scales the uint8 frames by ``/ 255`` (``normalize_images``,
its default); ours multiplies by ``1/255``. ``stable_baselines3`` is imported only when the class
is first asked for (``pip install -e ".[sb3]"``).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from agents.core.convnets import PAPER_CONV, PAPER_HIDDEN, conv_output_shape
from agents.sb3.common import INSTALL

__all__ = ["PaperCNN", "paper_cnn_class", "paper_policy_kwargs"]  # noqa: F822

_CLASS: type | None = None


def paper_cnn_class() -> type:
    """The :class:`PaperCNN` class (built on first use; ImportError without SB3)."""
    global _CLASS
    if _CLASS is None:
        try:
            from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
        except ImportError:
            raise ImportError(f"agents.sb3.PaperCNN needs stable-baselines3: {INSTALL}") from None
        from torch import nn

        class PaperCNN(BaseFeaturesExtractor):
            """The paper's convolutional trunk (``conv``: (features, kernel, stride) per layer,
            ReLU after each, flattened) on channels-first frames ``[B, C, H, W]``."""

            def __init__(self, observation_space: Any,
                         conv: Sequence[Sequence[int]] = PAPER_CONV) -> None:
                channels, height, width = (int(v) for v in observation_space.shape)
                conv = tuple(tuple(int(v) for v in layer) for layer in conv)
                c, rows, cols = conv_output_shape(height, width, conv)
                super().__init__(observation_space, features_dim=c * rows * cols)
                layers: list[nn.Module] = []
                inputs = channels
                for features, kernel, stride in conv:
                    layers += [nn.Conv2d(inputs, features, kernel, stride=stride), nn.ReLU()]
                    inputs = features
                self.cnn = nn.Sequential(*layers, nn.Flatten())

            def forward(self, observations):
                return self.cnn(observations)

        PaperCNN.__module__ = __name__
        PaperCNN.__qualname__ = "PaperCNN"
        _CLASS = PaperCNN
    return _CLASS


def paper_policy_kwargs(conv: Sequence[Sequence[int]] = PAPER_CONV,
                        hidden: Sequence[int] = PAPER_HIDDEN, **extra: Any) -> dict[str, Any]:
    """``policy_kwargs`` for SB3's DQN ``CnnPolicy`` that make its ``q_net`` our network:
    :class:`PaperCNN` with ``conv``, then ``hidden`` tanh layers and one output per action
    (``extra`` is added, e.g. ``normalize_images``)."""
    from torch import nn

    return {"features_extractor_class": paper_cnn_class(),
            "features_extractor_kwargs": {"conv": tuple(tuple(c) for c in conv)},
            "net_arch": [int(h) for h in hidden], "activation_fn": nn.Tanh, **extra}


def __getattr__(name: str) -> Any:
    if name == "PaperCNN":
        return paper_cnn_class()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
