"""DQN on CartPole-v1 in the style of CleanRL's dqn.py, recorded by agents.record.

The lines ending in ``# record`` are all that recording adds. ``q=q_network.network``: the
Sequential inside QNetwork, so the plain MLP is stored as weights (QNetwork itself has a
forward of its own, which the recorder would record as decisions on a probe grid instead).
Run it, then analyse:

    python cleanrl_dqn.py                          # runs/CartPole-v1__cleanrl_dqn__1/...
    volatility analyze runs/CartPole-v1__cleanrl_dqn__1 --window all
"""
import argparse
import dataclasses
import random
import time
from dataclasses import dataclass

import gymnasium as gym
import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

import agents  # record


@dataclass
class Args:
    exp_name: str = "cleanrl_dqn"
    """the name of this experiment"""
    seed: int = 1
    """seed of the experiment"""
    env_id: str = "CartPole-v1"
    """the id of the environment"""
    total_timesteps: int = 10000
    """total timesteps of the experiments"""
    learning_rate: float = 2.5e-4
    """the learning rate of the optimizer"""
    buffer_size: int = 10000
    """the replay memory buffer size"""
    gamma: float = 0.99
    """the discount factor gamma"""
    tau: float = 1.0
    """the target network update rate"""
    target_network_frequency: int = 500
    """the timesteps it takes to update the target network"""
    batch_size: int = 128
    """the batch size of sample from the replay memory"""
    start_e: float = 1.0
    """the starting epsilon for exploration"""
    end_e: float = 0.05
    """the ending epsilon for exploration"""
    exploration_fraction: float = 0.5
    """the fraction of `total-timesteps` it takes from start-e to go end-e"""
    learning_starts: int = 1000
    """timestep to start learning"""
    train_frequency: int = 10
    """the frequency of training"""


def parse_args() -> Args:
    """``--total-timesteps 5000`` and so on, one flag per field of Args (what tyro.cli does)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    for field in dataclasses.fields(Args):
        parser.add_argument(f"--{field.name.replace('_', '-')}", type=type(field.default),
                            default=field.default)
    return Args(**vars(parser.parse_args()))


class QNetwork(nn.Module):
    def __init__(self, env):
        super().__init__()
        self.network = nn.Sequential(
            nn.Linear(int(np.prod(env.observation_space.shape)), 120),
            nn.ReLU(),
            nn.Linear(120, 84),
            nn.ReLU(),
            nn.Linear(84, env.action_space.n),
        )

    def forward(self, x):
        return self.network(x)


class ReplayBuffer:
    """The last ``size`` transitions, sampled uniformly."""

    def __init__(self, size, obs_dim, rng):
        self.obs = np.zeros((size, obs_dim), np.float32)
        self.next_obs = np.zeros((size, obs_dim), np.float32)
        self.actions = np.zeros(size, np.int64)
        self.rewards = np.zeros(size, np.float32)
        self.dones = np.zeros(size, np.float32)
        self.size, self.pos, self.full, self.rng = size, 0, False, rng

    def add(self, obs, next_obs, action, reward, done):
        i = self.pos
        self.obs[i], self.next_obs[i], self.actions[i] = obs, next_obs, action
        self.rewards[i], self.dones[i] = reward, done
        self.pos = (self.pos + 1) % self.size
        self.full = self.full or self.pos == 0

    def sample(self, batch_size):
        i = self.rng.integers(self.size if self.full else self.pos, size=batch_size)
        return (torch.as_tensor(self.obs[i]), torch.as_tensor(self.actions[i]),
                torch.as_tensor(self.next_obs[i]), torch.as_tensor(self.rewards[i]),
                torch.as_tensor(self.dones[i]))


def linear_schedule(start_e: float, end_e: float, duration: int, t: int):
    slope = (end_e - start_e) / duration
    return max(slope * t + start_e, end_e)


if __name__ == "__main__":
    args = parse_args()
    run_name = f"{args.env_id}__{args.exp_name}__{args.seed}"

    # TRY NOT TO MODIFY: seeding
    random.seed(args.seed)
    torch.manual_seed(args.seed)
    torch.backends.cudnn.deterministic = True
    torch.set_num_threads(1)  # small networks: one thread is fastest

    env = gym.make(args.env_id)
    env.action_space.seed(args.seed)
    assert isinstance(env.action_space, gym.spaces.Discrete), "only discrete actions"

    q_network = QNetwork(env)
    optimizer = torch.optim.Adam(q_network.parameters(), lr=args.learning_rate)
    target_network = QNetwork(env)
    target_network.load_state_dict(q_network.state_dict())
    rb = ReplayBuffer(args.buffer_size, env.observation_space.shape[0],
                      np.random.default_rng(args.seed))
    rec = agents.record(f"runs/{run_name}", env, q=q_network.network, algorithm="dqn",  # record
                        seed=args.seed, config=vars(args), force=True)  # record
    start_time = time.time()

    # TRY NOT TO MODIFY: start the game
    obs, _ = env.reset(seed=args.seed)
    episode, episodic_return, episodic_length = 0, 0.0, 0
    for global_step in range(args.total_timesteps):
        # ALGO LOGIC: put action logic here
        epsilon = linear_schedule(args.start_e, args.end_e,
                                  args.exploration_fraction * args.total_timesteps, global_step)
        if random.random() < epsilon:
            action = env.action_space.sample()
        else:
            with torch.no_grad():
                q_values = q_network(torch.as_tensor(obs))
            action = int(torch.argmax(q_values).item())

        # TRY NOT TO MODIFY: execute the game and log data.
        next_obs, reward, termination, truncation, info = env.step(action)
        episodic_return, episodic_length = episodic_return + reward, episodic_length + 1
        rec.transition(obs, action, reward, next_obs, termination)  # record
        rb.add(obs, next_obs, action, reward, termination)
        obs = next_obs
        if termination or truncation:
            episode += 1
            rec.training(step=global_step, ret=episodic_return, length=episodic_length)  # record
            if episode % 20 == 0:
                print(f"global_step={global_step}, episodic_return={episodic_return}")
            obs, _ = env.reset()
            episodic_return, episodic_length = 0.0, 0

        # ALGO LOGIC: training.
        if global_step > args.learning_starts:
            if global_step % args.train_frequency == 0:
                observations, actions, next_observations, rewards, dones = rb.sample(
                    args.batch_size)
                with torch.no_grad():
                    target_max, _ = target_network(next_observations).max(dim=1)
                    td_target = rewards + args.gamma * target_max * (1 - dones)
                old_val = q_network(observations).gather(1, actions[:, None]).squeeze()
                loss = F.mse_loss(td_target, old_val)

                # optimize the model
                optimizer.zero_grad()
                loss.backward()
                optimizer.step()
                rec.update(step=global_step, episode=episode)  # record

            # update target network
            if global_step % args.target_network_frequency == 0:
                for target_param, q_param in zip(target_network.parameters(),
                                                 q_network.parameters()):
                    target_param.data.copy_(
                        args.tau * q_param.data + (1.0 - args.tau) * target_param.data)

    rec.close()  # record
    print(f"SPS: {int(args.total_timesteps / (time.time() - start_time))}; run: {rec.path}")
    env.close()
