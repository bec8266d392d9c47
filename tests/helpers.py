"""Tiny float64 networks, their data, and a toy environment, shared by several test files."""

import numpy as np
import torch

from kshot_paper.networks import QNetwork, SquashedGaussianPolicy

DT = torch.float64


def make_nets(obs_dim=3, ctx_dim=2, act_dim=2, hidden=(5,), seed=0):
    """A tiny float64 policy (actions in [-1, 2]) and Q-network."""
    torch.manual_seed(seed)
    low, high = [-1.0] * act_dim, [2.0] * act_dim
    policy = SquashedGaussianPolicy(obs_dim, ctx_dim, act_dim, low, high, hidden).to(DT)
    return policy, QNetwork(obs_dim, act_dim, ctx_dim, hidden).to(DT)


def make_data(policy, n, m, seed=1):
    """``[N, M, ·]`` states, contexts, noise and the pre-tanh actions that noise gives."""
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(n, m, policy.obs_dim, generator=g, dtype=DT)
    ctx = torch.randn(n, m, policy.context_dim, generator=g, dtype=DT)
    eps = torch.randn(n, m, policy.act_dim, generator=g, dtype=DT)
    with torch.no_grad():
        _, _, pre_tanh = policy(obs, ctx, eps)
    return obs, ctx, eps, pre_tanh


class LineEnv:
    """A deterministic 1-D env: obs = (position, step); terminates past ``limit`` (as Ant's
    unhealthy state does)."""

    def __init__(self, limit=None):
        import gymnasium as gym

        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (2,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
        self.limit = limit

    def reset(self, seed=None, options=None):
        self.x, self.t = float(seed % 7) / 10, 0
        return np.array([self.x, 0.0], np.float32), {}

    def step(self, a):
        self.x += float(a[0])
        self.t += 1
        term = self.limit is not None and self.x > self.limit
        return np.array([self.x, self.t], np.float32), self.x, term, False, {"t": self.t}
