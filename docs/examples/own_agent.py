"""A plain torch Q-network of its own shape on the swing-up env, every Adam update recorded."""
import sys

import gymnasium as gym
import numpy as np
import torch

import agents  # noqa: F401  (registers agents:CartPoleSwingUp-v0)
from agents.core.store import ArraySpec, RunWriter
from agents.tasks.swingup import SwingUpTask

out, steps = sys.argv[1], int(sys.argv[2])
torch.manual_seed(0)
rng = np.random.default_rng(0)
env, task = gym.make("agents:CartPoleSwingUp-v0"), SwingUpTask()
q = torch.nn.Sequential(torch.nn.Linear(4, 32), torch.nn.Tanh(), torch.nn.Linear(32, 3))
adam = torch.optim.Adam(q.parameters(), lr=1e-3)
dims = {"w0": ("input", "hidden0"), "b0": ("hidden0",), "w1": ("hidden0", "output"),
        "b1": ("output",)}
weights = lambda: {n: p.detach().t()[None] for n, p in zip(dims, q.parameters())}  # noqa: E731
arrays = {n: ArraySpec(("update", "member", *dims[n]), w.shape) for n, w in weights().items()}
model = {"kind": "mlp", "layers": [[4, 32], [32, 3]], "activation": "tanh", "output": "q",
         "action_input": False, "inputs": [{"name": v.name, "scale": 1.0} for v in task.state]}
with RunWriter.create(out, task=task.to_meta(), action_space=task.action_space,
                      decision_model=model, arrays=arrays, algorithm="mydqn", seed=0,
                      ensemble_size=1, config={"lr": 1e-3}, state_dim=4, force=True) as run:
    run.add_update(weights(), step=0)  # update 0: the initial weights
    s, memory = env.reset(seed=0)[0], []
    for t in range(1, steps + 1):
        with torch.no_grad():
            a = int(q(torch.as_tensor(s)).argmax()) if rng.random() > 0.1 else int(rng.integers(3))
        s2, r, *_ = env.step(a)
        run.add_transition(s, a - 1.0, r, s2)  # the action *value*: -1, 0, +1
        memory.append((s, a, r, s2))
        s = s2
        if t % 10 == 0:  # one Adam update on 64 remembered transitions
            S, A, R, S2 = (torch.as_tensor(np.array(x)) for x in
                           zip(*(memory[i] for i in rng.integers(len(memory), size=64))))
            with torch.no_grad():
                target = R.float() + 0.95 * q(S2).amax(1)
            loss = (q(S).gather(1, A[:, None])[:, 0] - target).square().mean()
            adam.zero_grad(), loss.backward(), adam.step()
            run.add_update(weights(), step=t, episode=t // 1000, replay=1)
        if t % 1000 == 0:
            run.flush()
