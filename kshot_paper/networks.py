"""The networks of Fig. 1 (right) and section 4.2, apart from the algorithm that trains them.

* :class:`ContextEncoder` enc_φ — a linear embedding of each transition (s_t, a_t, r_t, s_{t+1})
  fed through an LSTM; the context c_t is the LSTM output, deterministic, with c_0 = 0.
* :class:`SquashedGaussianPolicy` π_θ(a|s,c) — a Gaussian on [s, c], squashed by tanh into the
  action box, with the reparameterized action a = μ_θ(ε; s|c), ε ~ N(0, I).
* :class:`QNetwork` Q_ψ(s,a|c) and :class:`ValueNetwork` V_η(s|c); the target V̂_η' is a copy of
  V_η updated by :func:`soft_update` (Algorithm 1, line 16).

Context convention used everywhere in the package: for a task sequence of transitions
x_0, x_1, ..., x_{T-1} (x_t = (s_t, a_t, r_t, s_{t+1})), ``contexts[t]`` is the encoding of
x_0..x_{t-1}, i.e. the context *before* s_t is acted on (``contexts[0] = 0``), and
``contexts[t + 1]`` includes x_t. Eq. (9) uses ``contexts[t]`` for Q(s_t, a_t|·) and
``contexts[t + 1]`` for V̂(s_{t+1}|·).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import nn
from torch.distributions import Normal, TanhTransform

LOG_STD_MIN = -5.0
LOG_STD_MAX = 2.0


def mlp(in_dim: int, hidden: Sequence[int], out_dim: int) -> nn.Sequential:
    """A ReLU multilayer perceptron ``in_dim -> hidden... -> out_dim``."""
    layers: list[nn.Module] = []
    last = in_dim
    for width in hidden:
        layers += [nn.Linear(last, width), nn.ReLU()]
        last = width
    layers.append(nn.Linear(last, out_dim))
    return nn.Sequential(*layers)


LSTMState = tuple[torch.Tensor, torch.Tensor]


class ContextEncoder(nn.Module):
    """enc_φ: transition → linear embedding → LSTM → context c (Fig. 1, right).

    The hidden state is carried across the episodes of one task and reset (to zeros) for a new
    task; the caller decides when by calling :meth:`initial_state`. Two paths give the same
    contexts: :meth:`step` (one transition per task, batched across tasks, while acting) and
    :meth:`sequence` (whole stored sequences, batched across sequences, while training).
    """

    def __init__(self, obs_dim: int, act_dim: int, context_dim: int = 32, embed_dim: int = 64):
        super().__init__()
        self.obs_dim, self.act_dim = obs_dim, act_dim
        self.context_dim = context_dim
        self.embed = nn.Linear(2 * obs_dim + act_dim + 1, embed_dim)
        self.lstm = nn.LSTM(embed_dim, context_dim, batch_first=True)

    @staticmethod
    def transition(obs, act, rew, next_obs) -> torch.Tensor:
        """Concatenate (s_t, a_t, r_t, s_{t+1}) along the last axis; ``rew`` has no feature axis."""
        return torch.cat([obs, act, rew.unsqueeze(-1), next_obs], dim=-1)

    def initial_state(self, batch: int, device=None) -> LSTMState:
        """Zero hidden and cell state for ``batch`` new tasks (so c_0 = 0)."""
        weight = self.embed.weight  # the state lives where, and in the dtype, the module does
        device = weight.device if device is None else device
        z = torch.zeros(1, batch, self.context_dim, device=device, dtype=weight.dtype)
        return z, z.clone()

    def step(self, obs, act, rew, next_obs, state: LSTMState) -> tuple[torch.Tensor, LSTMState]:
        """Encode one transition per task (inputs ``[B, ·]``); returns c_{t+1} ``[B, C]``, state."""
        x = torch.relu(self.embed(self.transition(obs, act, rew, next_obs)))
        x = x.unsqueeze(1)
        out, state = self.lstm(x, state)
        return out[:, 0], state

    def sequence(self, obs, act, rew, next_obs, lengths: torch.Tensor | None = None):
        """Encode whole sequences: inputs ``[B, T, ·]``; returns contexts ``[B, T + 1, C]``.

        ``contexts[:, t]`` encodes transitions ``0..t-1`` (``contexts[:, 0] = 0``). With
        ``lengths`` (``[B]``, valid transitions at the front of each row), rows are packed so the
        padding never reaches the LSTM; contexts past a row's length are zero.
        """
        b, t = obs.shape[:2]
        x = torch.relu(self.embed(self.transition(obs, act, rew, next_obs)))
        if lengths is None:
            out, _ = self.lstm(x)
        else:
            packed = nn.utils.rnn.pack_padded_sequence(
                x, lengths.cpu(), batch_first=True, enforce_sorted=False
            )
            out, _ = self.lstm(packed)
            out, _ = nn.utils.rnn.pad_packed_sequence(out, batch_first=True, total_length=t)
        c0 = out.new_zeros(b, 1, self.context_dim)
        return torch.cat([c0, out], dim=1)


def squashed_gaussian(
    mean: torch.Tensor,
    log_std: torch.Tensor,
    eps: torch.Tensor,
    action_scale: torch.Tensor,
    action_bias: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Reparameterized tanh-Gaussian: a = bias + scale·tanh(mean + std·ε).

    Returns ``(action, log_prob, pre_tanh)``; ``log_prob`` is the density of the squashed action,
    log N(u; mean, std) − Σ log|d a / d u|, with the numerically stable tanh Jacobian of
    ``torch.distributions.TanhTransform``. Shapes: ``[..., A]`` in, log_prob ``[...]``.
    """
    std = log_std.exp()
    pre_tanh = mean + std * eps
    squashed = torch.tanh(pre_tanh)
    log_prob = Normal(mean, std).log_prob(pre_tanh)
    log_prob = log_prob - TanhTransform().log_abs_det_jacobian(pre_tanh, squashed)
    log_prob = log_prob.sum(-1) - torch.log(action_scale).sum()
    return action_bias + action_scale * squashed, log_prob, pre_tanh


def squashed_gaussian_log_prob(mean, log_std, pre_tanh, action_scale) -> torch.Tensor:
    """log π of the squashed action whose pre-tanh value is ``pre_tanh`` (stable, no atanh)."""
    squashed = torch.tanh(pre_tanh)
    log_prob = Normal(mean, log_std.exp()).log_prob(pre_tanh)
    log_prob = log_prob - TanhTransform().log_abs_det_jacobian(pre_tanh, squashed)
    return log_prob.sum(-1) - torch.log(action_scale).sum()


class SquashedGaussianPolicy(nn.Module):
    """π_θ(a|s,c): an MLP on [s, c] giving a Gaussian's mean and log-std, squashed into the box.

    ``forward(obs, context, eps)`` returns ``(action, log_prob, pre_tanh)`` with the
    reparameterized action a = μ_θ(ε; s|c). Passing the stored ε of the trial phase reproduces the
    stored action (eq. 17 reuses the ε_i). All inputs ``[..., ·]``.
    """

    def __init__(
        self,
        obs_dim: int,
        context_dim: int,
        act_dim: int,
        action_low: Sequence[float],
        action_high: Sequence[float],
        hidden: Sequence[int] = (256, 256),
    ):
        super().__init__()
        self.obs_dim, self.context_dim, self.act_dim = obs_dim, context_dim, act_dim
        self.body = mlp(obs_dim + context_dim, hidden, 2 * act_dim)
        low = torch.as_tensor(action_low, dtype=torch.float32)
        high = torch.as_tensor(action_high, dtype=torch.float32)
        if low.shape != (act_dim,) or high.shape != (act_dim,) or not torch.all(high > low):
            raise ValueError(
                f"action bounds must be two length-{act_dim} vectors with high > low, "
                f"got low={low.tolist()}, high={high.tolist()}"
            )
        self.register_buffer("action_scale", (high - low) / 2)
        self.register_buffer("action_bias", (high + low) / 2)

    def mean_log_std(self, obs, context) -> tuple[torch.Tensor, torch.Tensor]:
        mean, log_std = self.body(torch.cat([obs, context], dim=-1)).chunk(2, dim=-1)
        return mean, log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)

    def forward(self, obs, context, eps):
        mean, log_std = self.mean_log_std(obs, context)
        return squashed_gaussian(mean, log_std, eps, self.action_scale, self.action_bias)

    def log_prob(self, obs, context, pre_tanh) -> torch.Tensor:
        """log π_θ(a|s,c) of a stored action, given by its pre-tanh value (score-function paths)."""
        mean, log_std = self.mean_log_std(obs, context)
        return squashed_gaussian_log_prob(mean, log_std, pre_tanh, self.action_scale)

    def deterministic(self, obs, context) -> torch.Tensor:
        """The squashed mean action (ε = 0)."""
        mean, _ = self.mean_log_std(obs, context)
        return self.action_bias + self.action_scale * torch.tanh(mean)


class QNetwork(nn.Module):
    """Q_ψ(s, a|c): an MLP on [s, a, c] returning ``[...]``."""

    def __init__(self, obs_dim: int, act_dim: int, context_dim: int, hidden=(256, 256)):
        super().__init__()
        self.body = mlp(obs_dim + act_dim + context_dim, hidden, 1)

    def forward(self, obs, act, context) -> torch.Tensor:
        return self.body(torch.cat([obs, act, context], dim=-1)).squeeze(-1)


class ValueNetwork(nn.Module):
    """V_η(s|c) (and the target V̂_η'): an MLP on [s, c] returning ``[...]``."""

    def __init__(self, obs_dim: int, context_dim: int, hidden=(256, 256)):
        super().__init__()
        self.body = mlp(obs_dim + context_dim, hidden, 1)

    def forward(self, obs, context) -> torch.Tensor:
        return self.body(torch.cat([obs, context], dim=-1)).squeeze(-1)


@torch.no_grad()
def soft_update(target: nn.Module, source: nn.Module, delta: float) -> None:
    """Algorithm 1, line 16: η' ← (1 − δ) η' + δ η, parameter by parameter, in place."""
    if not 0.0 <= delta <= 1.0 or math.isnan(delta):
        raise ValueError(f"soft-update rate delta must be in [0, 1], got {delta!r}")
    for t, s in zip(target.parameters(), source.parameters(), strict=True):
        t.lerp_(s, delta)
