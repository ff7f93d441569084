"""Ensemble networks: batched == per member, hand-written gradient == autograd, init."""

import math

import pytest
import torch

from agents.core.nets import (
    ACTIVATIONS,
    SWINGUP_ACTIONS,
    EnsembleMLP,
    mlp_forward,
    mse_objective,
    mse_value_and_grad,
    q_all_actions,
    swingup_q_inputs,
    swingup_q_network,
)
from agents.optim import scg


@pytest.mark.parametrize("hidden", [(20,), (7, 5)])
@pytest.mark.parametrize("activation", ["tanh", "relu"])
def test_batched_forward_equals_each_member(hidden, activation):
    net = EnsembleMLP((3, 4), 5, hidden, 2, activation, generators=torch.Generator().manual_seed(0),
                      dtype=torch.float64)
    x = torch.randn(3, 4, 11, 5, dtype=torch.float64)
    out = net(x)
    assert out.shape == (3, 4, 11, 2)
    for s in range(3):
        for m in range(4):
            layers = []
            params = net.parameters_list()
            for i in range(len(params) // 2):
                lin = torch.nn.Linear(params[2 * i].shape[-2], params[2 * i].shape[-1],
                                      dtype=torch.float64)
                with torch.no_grad():
                    lin.weight.copy_(params[2 * i][s, m].T)
                    lin.bias.copy_(params[2 * i + 1][s, m])
                layers.append(lin)
                if i < len(params) // 2 - 1:
                    layers.append(torch.nn.Tanh() if activation == "tanh" else torch.nn.ReLU())
            member = torch.nn.Sequential(*layers)
            torch.testing.assert_close(out[s, m], member(x[s, m]), rtol=1e-12, atol=1e-12)


def test_shared_inputs_broadcast_to_every_member():
    net = EnsembleMLP((2, 3), 5, (20,), 1)
    x = torch.randn(9, 5)
    torch.testing.assert_close(net(x), net(x.expand(2, 3, 9, 5)))


@pytest.mark.parametrize("hidden", [(20,), (6, 4)])
@pytest.mark.parametrize("activation", ["tanh", "relu", "identity"])
def test_hand_written_gradient_matches_autograd(hidden, activation):
    g = torch.Generator().manual_seed(1)
    net = EnsembleMLP((2, 5), 5, hidden, 1, activation, generators=g, dtype=torch.float64)
    params = net.parameters_list()
    x = torch.randn(2, 5, 300, 5, generator=g, dtype=torch.float64)
    y = torch.randn(2, 5, 300, 1, generator=g, dtype=torch.float64)
    # A tiny chunk budget forces several chunks, including a ragged last one.
    loss, grads = mse_value_and_grad(params, x, y, batch_ndim=2, activation=activation,
                                     chunk_bytes=3 * 300 * max(hidden) * 4)
    leaves = [p.clone().requires_grad_(True) for p in params]
    ref = (mlp_forward(leaves, x, activation) - y).square().mean((-2, -1))
    ref_grads = torch.autograd.grad(ref.sum(), leaves)
    torch.testing.assert_close(loss, ref.detach(), rtol=1e-12, atol=1e-12)
    for mine, theirs in zip(grads, ref_grads):
        torch.testing.assert_close(mine, theirs, rtol=1e-10, atol=1e-12)


def test_initialisation_is_independent_bounded_and_per_seed_reproducible():
    gens = [torch.Generator().manual_seed(s) for s in (10, 11, 12)]
    together = swingup_q_network((3, 8), generators=gens).parameters_list()
    alone = swingup_q_network((1, 8), generators=[torch.Generator().manual_seed(11)])
    for a, b in zip(together, alone.parameters_list()):
        assert torch.equal(a[1], b[0]), "a seed's weights must not depend on its neighbours"
    w0 = together[0]
    assert w0.abs().max() <= 1 / math.sqrt(5)
    # Members differ from each other.
    assert not torch.equal(w0[0, 0], w0[0, 1])


def test_parameters_round_trip_and_shape_errors():
    net = EnsembleMLP((4,), 3, (6,), 2, generators=torch.Generator().manual_seed(2))
    again = EnsembleMLP.from_parameters(net.parameters_list())
    x = torch.randn(4, 10, 3)
    torch.testing.assert_close(again(x), net(x))
    assert again.describe()["layers"] == [[3, 6], [6, 2]]
    with pytest.raises(ValueError, match="shape"):
        net.set_parameters([torch.zeros(4, 3, 7), *net.parameters_list()[1:]])
    with pytest.raises(ValueError, match="activation"):
        EnsembleMLP((2,), 3, (4,), 1, activation="sigmoidish")


def test_q_all_actions_matches_explicit_inputs():
    gen = torch.Generator().manual_seed(3)
    net = swingup_q_network((2, 3), generators=gen, dtype=torch.float64)
    params = net.parameters_list()
    states = torch.randn(2, 3, 17, 4, dtype=torch.float64)
    q = q_all_actions(params, states)
    assert q.shape == (2, 3, 17, 3)
    for k, a in enumerate(SWINGUP_ACTIONS):
        inputs = swingup_q_inputs(states, torch.full(states.shape[:-1], a, dtype=torch.float64))
        torch.testing.assert_close(q[..., k], net(inputs)[..., 0], rtol=1e-12, atol=1e-12)


def test_scg_with_hand_written_gradient_fits_a_regression():
    g = torch.Generator().manual_seed(4)
    net = swingup_q_network((2, 3), generators=g, dtype=torch.float64)
    x = torch.rand(2, 3, 200, 5, generator=g, dtype=torch.float64) * 2 - 1
    y = torch.sin(3 * x[..., :1]) * x[..., 1:2]
    start_loss, _ = mse_value_and_grad(net.parameters_list(), x, y, batch_ndim=2)
    result = scg(None, net.parameters_list(), iterations=60, batch_ndim=2,
                 value_and_grad=mse_objective(x, y, batch_ndim=2))
    assert (result.loss < 0.2 * start_loss).all()


def test_one_activation_table_serves_forward_and_gradient():
    assert set(ACTIVATIONS) == {"tanh", "relu", "identity"}
    x = torch.tensor([-2.0, -0.0, 0.0, 0.5, 3.0])
    torch.testing.assert_close(ACTIVATIONS["tanh"](x), torch.tanh(x), rtol=0, atol=0)
    torch.testing.assert_close(ACTIVATIONS["relu"](x), torch.relu(x), rtol=0, atol=0)
    assert ACTIVATIONS["identity"](x) is x
    # In place (as the hand-written gradient uses them): the same values, into the input.
    for name, function in ACTIVATIONS.items():
        y = x.clone()
        assert function(y, out=y) is y
        assert torch.equal(y, function(x)), name


def test_mlp_forward_takes_any_leading_batch_dims():
    net = EnsembleMLP((2, 3, 4), 5, (6,), 2, "relu", generators=torch.Generator().manual_seed(5))
    params = net.parameters_list()
    x = torch.randn(2, 3, 4, 7, 5)
    out = mlp_forward(params, x, "relu")
    assert out.shape == (2, 3, 4, 7, 2)
    single = [p[1, 2, 3] for p in params]  # one network, no batch dims
    torch.testing.assert_close(mlp_forward(single, x[1, 2, 3], "relu"), out[1, 2, 3])
    with pytest.raises(ValueError, match="unknown activation 'soft'.*tanh, relu, identity"):
        mlp_forward(params, x, "soft")


@pytest.mark.parametrize(("hidden", "activation", "seed", "pins"), [
    ((20,), "tanh", None, {"AVX512": (2.536236524581909, 85.57272634535911),
                           "AVX2": (2.5362367630004883, 85.57272681588074)}),
    ((6, 4), "relu", 8, {"AVX512": (0.7655541896820068, 5.771884990714625),
                         "AVX2": (0.7655541896820068, 5.771884964080073)}),
])
def test_the_hand_written_gradient_is_unchanged_bit_for_bit(hidden, activation, seed, pins):
    # Sums pinned from the implementation before the activation table (float32): SCG's
    # gradients, and so every checkpoint, must not move by a bit. The last bits depend on the
    # vector kernels torch picks for the processor (bits are promised per machine), so the pin
    # is per CPU capability; on another one the sums must still agree to float32 rounding.
    capability = torch.backends.cpu.get_cpu_capability()
    g = torch.Generator().manual_seed(7)
    tanh_params = swingup_q_network((2, 3), generators=g).parameters_list()
    params = tanh_params if seed is None else EnsembleMLP(
        (2, 3), 5, hidden, 1, activation, generators=torch.Generator().manual_seed(seed)
    ).parameters_list()
    x = torch.rand(2, 3, 50, 5, generator=g)
    y = torch.rand(2, 3, 50, 1, generator=g)
    loss, grads = mse_value_and_grad(params, x, y, batch_ndim=2, activation=activation)
    sums = (float(loss.sum()), float(sum(d.double().abs().sum() for d in grads)))
    if capability in pins:
        assert sums == pins[capability]
    else:
        for pinned in pins.values():
            assert sums == pytest.approx(pinned, rel=1e-6)
