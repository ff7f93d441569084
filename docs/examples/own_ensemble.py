"""Three Q-networks of your own on Acrobot-v1 (a voting ensemble), recorded by agents.record."""
import sys

import gymnasium as gym
import numpy as np
import torch
from torch import nn

import agents
from agents.core.voting import vote  # the ensemble's decision: the members' majority

out, steps = sys.argv[1], int(sys.argv[2])
torch.manual_seed(0)
rng = np.random.default_rng(0)
env = gym.make("Acrobot-v1")
nets = [nn.Sequential(nn.Linear(6, 64), nn.ReLU(), nn.Linear(64, 64), nn.ReLU(), nn.Linear(64, 3))
        for _ in range(3)]
rmsprop = torch.optim.RMSprop([p for net in nets for p in net.parameters()], lr=1e-3)
act = lambda s: int(vote(torch.stack([net(torch.as_tensor(s)) for net in nets])))  # noqa: E731
with agents.record(out, env, q=nets, config={"lr": 1e-3}, force=True) as rec:  # recorder
    s, episode, memory = env.reset(seed=0)[0], 0, []
    for t in range(1, steps + 1):
        with torch.no_grad():
            a = act(s) if rng.random() > 0.1 else int(rng.integers(3))
        s2, r, terminated, truncated, _ = env.step(a)
        rec.transition(s, a, r, s2, terminated)  # recorder
        memory.append((s, a, r, s2, terminated))
        s = s2
        if terminated or truncated:
            s, episode = env.reset()[0], episode + 1
        if t >= 64:  # one RMSprop step of every member on 64 remembered transitions
            S, A, R, S2, D = (torch.as_tensor(np.array(x)) for x in
                              zip(*(memory[i] for i in rng.integers(len(memory), size=64))))
            loss = 0.0
            for net in nets:
                with torch.no_grad():
                    target = R.float() + 0.99 * net(S2).amax(1) * (~D)
                loss = loss + (net(S).gather(1, A[:, None])[:, 0] - target).square().mean()
            rmsprop.zero_grad(), loss.backward(), rmsprop.step()
            rec.update(step=t, episode=episode)  # recorder
        if t % 500 == 0:  # a greedy episode from a seeded reset
            test, ret, length = gym.make("Acrobot-v1"), 0.0, 0
            o, done = test.reset(seed=t)[0], False
            while not done:
                with torch.no_grad():
                    o, r, *ends, _ = test.step(act(o))
                ret, length, done = ret + r, length + 1, any(ends)
            rec.evaluation(step=t, ret=ret, env_seed=t, length=length)  # recorder
