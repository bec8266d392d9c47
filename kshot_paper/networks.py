"""The networks of Fig. 1 (right) and section 4.2, apart from the algorithm that trains them.

* :class:`ContextEncoder` enc_φ — a linear embedding of each transition (s_t, a_t, r_t, s_{t+1})
  fed through an LSTM; the context c_t is the LSTM output, deterministic, with c_0 = 0.
* :class:`SquashedGaussianPolicy` π_θ(a|s,c) — a Gaussian on [s, c], squashed by tanh into the
  action box, with the reparameterized action a = μ_θ(ε; s|c), ε ~ N(0, I).
* :class:`QNetwork` Q_ψ(s,a|c) (or :class:`TwinQNetwork`, the minimum of two) and
  :class:`ValueNetwork` V_η(s|c); the target V̂_η' is a copy of V_η updated by
  :func:`soft_update` (Algorithm 1, line 16).

Context convention used everywhere in the package: for a task sequence of transitions
x_0, x_1, ..., x_{T-1} (x_t = (s_t, a_t, r_t, s_{t+1})), ``contexts[t]`` is the encoding of
x_0..x_{t-1}, i.e. the context *before* s_t is acted on (``contexts[0] = 0``), and
``contexts[t + 1]`` includes x_t. Eq. (9) uses ``contexts[t]`` for Q(s_t, a_t|·) and
``contexts[t + 1]`` for V̂(s_{t+1}|·).
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Sequence

import numpy as np
import torch
from torch import nn

LOG_STD_MIN = -5.0
LOG_STD_MAX = 2.0


class _ReLUConstantMask(torch.autograd.Function):
    """relu(x) whose backward, ``grad · [x > 0]``, is differentiable in ``grad`` only.

    relu'' = 0 almost everywhere, so the mask is a constant of the backward graph. Autograd's
    own ReLU records the mask's dependence on x and, in a double backward, sends zeros back
    through everything that computed x; this one records nothing there. Same values, same
    first and second derivatives.
    """

    generate_vmap_rule = True  # so that vmap(functional_call(...)) still works

    @staticmethod
    def forward(x):
        return torch.relu(x)

    @staticmethod
    def setup_context(ctx, inputs, output):
        ctx.save_for_backward(output)

    @staticmethod
    def backward(ctx, grad):
        (out,) = ctx.saved_tensors
        return torch.ops.aten.threshold_backward(grad, out.detach(), 0)


class ReLU(nn.ReLU):
    """``nn.ReLU`` for networks that are differentiated twice (the meta-gradient, eq. (16)).

    Identical outputs and gradients; in a double backward it skips the ReLU's zero second
    derivative instead of propagating zeros through the layers below it (for the 2×256
    networks: 11 instead of 13 large matrix products per task in a meta-gradient, and no
    second derivative through Q_ψ at all, which is piecewise linear in a). Plain
    ``torch.relu`` when no gradient is recorded (acting).
    """

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if torch.is_grad_enabled() and x.requires_grad:
            return _ReLUConstantMask.apply(x)
        return torch.relu(x)


def mlp(in_dim: int, hidden: Sequence[int], out_dim: int, layer_norm: bool = False,
        dropout: float = 0.0) -> nn.Sequential:
    """A ReLU multilayer perceptron ``in_dim -> hidden... -> out_dim``; each hidden layer is
    Linear → [Dropout(``dropout``)] → [LayerNorm (``layer_norm``)] → ReLU, the order of DroQ's
    critics (Hiraoka et al., 2022)."""
    layers: list[nn.Module] = []
    last = in_dim
    for width in hidden:
        extra = [nn.Dropout(dropout)] if dropout > 0 else []
        extra += [nn.LayerNorm(width)] if layer_norm else []
        layers += [nn.Linear(last, width), *extra, ReLU()]
        last = width
    layers.append(nn.Linear(last, out_dim))
    return nn.Sequential(*layers)


def is_plain_mlp(body: nn.Module) -> bool:
    """Whether ``body`` is a ``nn.Sequential`` of ``nn.Linear`` and ``nn.ReLU`` layers only."""
    return isinstance(body, nn.Sequential) and all(
        isinstance(layer, nn.Linear | nn.ReLU) for layer in body)


def stacked_mlp(body: nn.Sequential, weights: dict[str, torch.Tensor], x: torch.Tensor,
                prefix: str = "") -> torch.Tensor:
    """The plain MLP ``body`` under N parameter sets at once, one batched matmul per layer.

    ``weights[prefix + "<i>.weight"]`` is ``[N, out, in]`` (bias ``[N, out]``) for layer i;
    ``x`` is ``[N, ..., in]`` and row block n of it goes through parameter set n. The same
    numbers as N :func:`torch.func.functional_call` calls (or a ``vmap`` over them), without
    the per-set Python overhead. See :func:`is_plain_mlp`.
    """
    n, lead = x.shape[0], x.shape[1:-1]
    h = x.reshape(n, -1, x.shape[-1])
    for i, layer in enumerate(body):
        if isinstance(layer, nn.Linear):
            w_t = weights[f"{prefix}{i}.weight"].transpose(1, 2)
            bias = weights.get(f"{prefix}{i}.bias")
            h = torch.bmm(h, w_t) if bias is None else torch.baddbmm(bias.unsqueeze(1), h, w_t)
        else:
            h = layer(h)
    return h.reshape(n, *lead, h.shape[-1])


LSTMState = tuple[torch.Tensor, torch.Tensor]


class ContextEncoder(nn.Module):
    """enc_φ: transition → linear embedding → LSTM → context c (Fig. 1, right).

    The hidden state is carried across the episodes of one task and reset (to zeros) for a new
    task; the caller decides when by calling :meth:`initial_state`. Two paths give the same
    contexts: :meth:`step` (one transition per task, batched across tasks, while acting) and
    :meth:`sequence` (whole stored sequences, batched across sequences, while training).
    """

    def __init__(self, obs_dim: int, act_dim: int, context_dim: int = 32, embed_dim: int = 64,
                 forget_bias: float = 1.0):
        super().__init__()
        self.obs_dim, self.act_dim = obs_dim, act_dim
        self.context_dim = context_dim
        self.embed = nn.Linear(2 * obs_dim + act_dim + 1, embed_dim)
        self.lstm = nn.LSTM(embed_dim, context_dim, batch_first=True)
        # Start the forget gate open (Jozefowicz et al., 2015): a context must keep what one
        # trial episode found through the next one, ~100 steps of near-constant input later.
        with torch.no_grad():
            self.lstm.bias_ih_l0[context_dim:2 * context_dim].fill_(forget_bias)
            self.lstm.bias_hh_l0[context_dim:2 * context_dim].zero_()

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
        # One cell step on the nn.LSTM's own weights: the arithmetic of ``self.lstm`` on a
        # length-1 sequence, without its per-call overhead (the sampler calls this every step).
        lstm = self.lstm
        h, c = torch.lstm_cell(x, (state[0][0], state[1][0]), lstm.weight_ih_l0,
                               lstm.weight_hh_l0, lstm.bias_ih_l0, lstm.bias_hh_l0)
        return h, (h.unsqueeze(0), c.unsqueeze(0))

    def sequence(self, obs, act, rew, next_obs, lengths: torch.Tensor | None = None,
                 create_graph: bool = False, host_lengths: np.ndarray | None = None):
        """Encode whole sequences: inputs ``[B, T, ·]``; returns contexts ``[B, T + 1, C]``.

        ``contexts[:, t]`` encodes transitions ``0..t-1`` (``contexts[:, 0] = 0``). With
        ``lengths`` (``[B]``, valid transitions at the front of each row), contexts past a row's
        length are zero. The LSTM runs over the padded rows, cut to the longest one, with no
        packing: it is causal, so a row's valid prefix never sees the padding after it, and the
        padded steps are masked out afterwards. (A packed batch of unequal lengths sends the CPU
        LSTM to a per-step kernel, 30-40x slower forward and backward.) ``create_graph``: the
        caller will differentiate the contexts twice, which cuDNN's LSTM cannot
        (:func:`lstm_backend`). ``host_lengths``: the same lengths as a numpy array, which the
        caller knows on the host; given, the cut and the masking are decided from it, with no
        read of a device value.
        """
        b, t = obs.shape[:2]
        known = lengths if host_lengths is None else host_lengths
        t_run = t if lengths is None else min(t, int(known.max()))
        x = torch.relu(self.embed(self.transition(obs[:, :t_run], act[:, :t_run],
                                                  rew[:, :t_run], next_obs[:, :t_run])))
        with lstm_backend(create_graph):
            out, _ = self.lstm(x)
        if lengths is not None and not bool((known >= t_run).all()):
            steps = torch.arange(t_run, device=out.device)
            out = out.masked_fill((steps[None] >= lengths.to(out.device)[:, None])[..., None], 0.0)
        c0 = out.new_zeros(b, 1, self.context_dim)
        pad = out.new_zeros(b, t - t_run, self.context_dim)
        return torch.cat([c0, out, pad], dim=1)


def lstm_backend(create_graph: bool):
    """The context manager :meth:`ContextEncoder.sequence` runs its LSTM in.

    cuDNN's LSTM has no double backward, so with ``create_graph`` (a gradient that will be
    differentiated again, as a meta-gradient's is) cuDNN is switched off and torch's own
    LSTM, made of differentiable matrix products, runs instead (on a CUDA device; on the
    CPU there is no cuDNN and both choices run the same kernel).
    """
    if create_graph:
        return torch.backends.cudnn.flags(enabled=False)
    return contextlib.nullcontext()


_LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)
_LOG_2 = math.log(2.0)


def _log_density_terms(log_std, pre_tanh, z, action_scale) -> torch.Tensor:
    """Σ over the action of log N(u; mean, std) − log|d a/d u|, with z = (u − mean)/std.

    log N = −z²/2 − log std − log √(2π); log|d a/d u| = log scale + 2·(log 2 − u − softplus(−2u)),
    the stable tanh Jacobian of ``torch.distributions.TanhTransform``. Written with as few tensor
    operations as the formula allows: the sampler evaluates it every step, the meta-gradient
    differentiates it twice.
    """
    per_dim = 2.0 * (pre_tanh + nn.functional.softplus(-2.0 * pre_tanh)) - log_std
    per_dim = torch.addcmul(per_dim, z, z, value=-0.5)
    constant = pre_tanh.shape[-1] * (_LOG_SQRT_2PI + 2.0 * _LOG_2) + torch.log(action_scale).sum()
    return per_dim.sum(-1) - constant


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
    ``torch.distributions.TanhTransform``; (u − mean)/std is ε itself, so the Gaussian term is
    −ε²/2 − log std − log √(2π). Shapes: ``[..., A]`` in, log_prob ``[...]``.
    """
    pre_tanh = torch.addcmul(mean, log_std.exp(), eps)
    action = torch.addcmul(action_bias, action_scale, torch.tanh(pre_tanh))
    return action, _log_density_terms(log_std, pre_tanh, eps, action_scale), pre_tanh


def squashed_gaussian_log_prob(mean, log_std, pre_tanh, action_scale) -> torch.Tensor:
    """log π of the squashed action whose pre-tanh value is ``pre_tanh`` (stable, no atanh)."""
    z = (pre_tanh - mean) * torch.exp(-log_std)
    return _log_density_terms(log_std, pre_tanh, z, action_scale)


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
        return self.split_output(self.body(torch.cat([obs, context], dim=-1)))

    @staticmethod
    def split_output(out: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The body's ``[..., 2A]`` output as (mean, log-std clamped to [−5, 2])."""
        mean, log_std = out.chunk(2, dim=-1)
        return mean, log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)

    def forward(self, obs, context, eps):
        mean, log_std = self.mean_log_std(obs, context)
        return squashed_gaussian(mean, log_std, eps, self.action_scale, self.action_bias)

    def log_prob(self, obs, context, pre_tanh) -> torch.Tensor:
        """log π_θ(a|s,c) of a stored action, given by its pre-tanh value (score-function paths)."""
        mean, log_std = self.mean_log_std(obs, context)
        return squashed_gaussian_log_prob(mean, log_std, pre_tanh, self.action_scale)


class QNetwork(nn.Module):
    """Q_ψ(s, a|c): an MLP on [s, a, c] returning ``[...]``."""

    def __init__(self, obs_dim: int, act_dim: int, context_dim: int, hidden=(256, 256),
                 layer_norm: bool = False, dropout: float = 0.0):
        super().__init__()
        self.body = mlp(obs_dim + act_dim + context_dim, hidden, 1, layer_norm, dropout)

    def forward(self, obs, act, context) -> torch.Tensor:
        return self.body(torch.cat([obs, act, context], dim=-1)).squeeze(-1)

    def heads(self, obs, act, context) -> tuple[torch.Tensor, ...]:
        """The critics L^Q (eq. 9) trains: this one."""
        return (self(obs, act, context),)


class TwinQNetwork(nn.Module):
    """Two critics Q_ψ1, Q_ψ2 whose minimum is the Q used everywhere (SAC's clipped double Q).

    An addition to the paper's single Q_ψ (the SAC paper it builds on trains two): every use of
    Q as a value (the V target of eq. (10), the adaptation step (17), the meta-objective) sees
    ``forward`` = min(Q_ψ1, Q_ψ2), which counters the overestimation a policy climbing one
    critic's errors produces; L^Q (eq. 9) trains each head on the same target (``heads``).
    """

    def __init__(self, obs_dim: int, act_dim: int, context_dim: int, hidden=(256, 256),
                 layer_norm: bool = False, dropout: float = 0.0):
        super().__init__()
        self.q1 = QNetwork(obs_dim, act_dim, context_dim, hidden, layer_norm, dropout)
        self.q2 = QNetwork(obs_dim, act_dim, context_dim, hidden, layer_norm, dropout)

    def heads(self, obs, act, context) -> tuple[torch.Tensor, torch.Tensor]:
        """The critics L^Q (eq. 9) trains: Q_ψ1 and Q_ψ2."""
        return self.q1(obs, act, context), self.q2(obs, act, context)

    def forward(self, obs, act, context) -> torch.Tensor:
        return torch.minimum(*self.heads(obs, act, context))


class ValueNetwork(nn.Module):
    """V_η(s|c) (and the target V̂_η'): an MLP on [s, c] returning ``[...]``."""

    def __init__(self, obs_dim: int, context_dim: int, hidden=(256, 256),
                 layer_norm: bool = False, dropout: float = 0.0):
        super().__init__()
        self.body = mlp(obs_dim + context_dim, hidden, 1, layer_norm, dropout)

    def forward(self, obs, context) -> torch.Tensor:
        return self.body(torch.cat([obs, context], dim=-1)).squeeze(-1)


@torch.no_grad()
def soft_update(target: nn.Module, source: nn.Module, delta: float) -> None:
    """Algorithm 1, line 16: η' ← (1 − δ) η' + δ η, parameter by parameter, in place."""
    if not 0.0 <= delta <= 1.0 or math.isnan(delta):
        raise ValueError(f"soft-update rate delta must be in [0, 1], got {delta!r}")
    for t, s in zip(target.parameters(), source.parameters(), strict=True):
        t.lerp_(s, delta)
