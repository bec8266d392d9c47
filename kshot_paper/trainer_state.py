"""What a K-shot run holds, apart from the steps of Algorithm 1 (:mod:`kshot_paper.trainer`).

:class:`TrainerState` builds, from the config, every part a checkpoint saves — the environments,
the networks and their optimizers, the temperature α, the replay buffer, the random streams
and the counters — and saves and restores them (:meth:`~TrainerState.state_dict`, the keys a
checkpoint holds). It also draws what the steps need from the random streams (the noise ε of
the policies, the reset seeds) and names where the run is for the errors of the finiteness
checks (:func:`check_finite`, :func:`check_finite_parameters`), which refuse a NaN or an
infinity the moment it appears.

On a GPU every read of a device value by Python waits for the device, so a run reads as few as
it can (``python -m kshot_paper.syncs`` counts them): the sampler acts with host copies of π and
φ (:meth:`TrainerState.refresh_host_copies`, one transfer of the weights), the trainer's own
finiteness checks are :class:`FiniteChecks`, read at a few flush points, and host data goes to
the device in one transfer that does not wait (:func:`to_device`).
"""

from __future__ import annotations

import copy
import math
import random as pyrandom
from dataclasses import dataclass

import numpy as np
import torch

from kshot_paper.envs.tasks import BENCHMARKS, make_env, meta_split
from kshot_paper.networks import (
    ContextEncoder,
    QNetwork,
    SquashedGaussianPolicy,
    TwinQNetwork,
    ValueNetwork,
)
from kshot_paper.replay import SequenceReplay
from kshot_paper.rules import ConfigError, check_memory, validate_config
from kshot_paper.syncs import host_read, to_device, to_host


class NonFiniteError(FloatingPointError):
    """A loss or a parameter became NaN or infinite; the message says where."""


def resolve_device(name: str) -> torch.device:
    """The torch device of the ``device`` key: ``auto`` is CUDA where there is one, else CPU."""
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda" and not torch.cuda.is_available():
        raise ConfigError("device='cuda' is not allowed here: torch finds no CUDA device "
                          f"(torch {torch.__version__}); use device='cpu' or 'auto'")
    return torch.device(name)


def adam(params, lr: float) -> torch.optim.Adam:
    """Adam with the fused kernel (one kernel for all parameters of the optimizer, on the CPU
    as on CUDA): the same update as the default implementation, ~4x faster a step here."""
    return torch.optim.Adam(params, lr=lr, fused=True)


@dataclass
class Rngs:
    """Every source of randomness of a run, so a checkpoint can restore all of them."""

    np: np.random.Generator
    torch: torch.Generator

    @classmethod
    def from_seed(cls, seed: int) -> Rngs:
        pyrandom.seed(seed)
        torch.manual_seed(seed)
        return cls(np.random.default_rng(seed), torch.Generator().manual_seed(seed))

    def state_dict(self) -> dict:
        return {"python": pyrandom.getstate(), "numpy": self.np.bit_generator.state,
                "torch_global": torch.get_rng_state(), "torch": self.torch.get_state()}

    def load_state_dict(self, s: dict) -> None:
        pyrandom.setstate(s["python"])
        self.np.bit_generator.state = s["numpy"]
        torch.set_rng_state(s["torch_global"])
        self.torch.set_state(s["torch"])


def check_finite(where: str, **values: torch.Tensor) -> None:
    """``NonFiniteError`` naming the first non-finite one of ``values``, read on the spot."""
    checks = FiniteChecks()
    checks.values(where, **values)
    checks.flush()


def _named_parameters(parts: dict) -> list[tuple[str, torch.Tensor]]:
    """``(part.name, tensor)`` of every parameter of ``parts`` (modules, or tensors: ``part.``)."""
    return [(f"{part}.{n}", p) for part, m in parts.items()
            for n, p in (m.named_parameters() if isinstance(m, torch.nn.Module) else [("", m)])]


def check_finite_parameters(where: str, **parts: torch.nn.Module | torch.Tensor) -> None:
    """``NonFiniteError`` naming the first non-finite parameter of ``parts`` (modules, tensors),
    read on the spot: one reduction per parameter and one sync for all of them."""
    checks = FiniteChecks()
    checks.parameters(where, **parts)
    checks.flush()


class FiniteChecks:
    """The trainer's finiteness checks, read at a few flush points instead of one by one.

    :meth:`values` and :meth:`parameters` record, on the device, one flag per checked tensor
    (the tests of :func:`check_finite` and :func:`check_finite_parameters`) with the message
    each would raise; :meth:`flush` reads all the flags recorded since the last flush at once
    and raises the :class:`NonFiniteError` of the first failing check, with the message it
    would have raised on the spot. The trainer flushes before anything steps an environment
    with its networks, before a checkpoint's state is taken and at the end of each iteration:
    a NaN computed on until the flush reaches no environment and no checkpoint, and what runs
    in between does not branch on values.
    """

    def __init__(self):
        self._pending: list[tuple[torch.Tensor, str, str, list[str]]] = []

    def values(self, where: str, **values: torch.Tensor) -> None:
        """As :func:`check_finite`: ``non-finite <name> in <where>``."""
        flags = torch.stack([torch.isfinite(v).all() for v in values.values()])
        self._pending.append((flags, "value", where, list(values)))

    def parameters(self, where: str, **parts: torch.nn.Module | torch.Tensor) -> None:
        """As :func:`check_finite_parameters`: ``non-finite parameter <name> after <where>``
        (a parameter's float64 sum is finite exactly when every element is)."""
        named = _named_parameters(parts)
        with torch.no_grad():
            flags = torch.isfinite(torch.stack([p.sum(dtype=torch.float64) for _, p in named]))
        self._pending.append((flags, "parameter", where, [n for n, _ in named]))

    def flush(self) -> None:
        """Read every flag recorded since the last flush (one sync); raise for the first that
        failed."""
        pending, self._pending = self._pending, []
        if not pending:
            return
        flags = torch.cat([f for f, *_ in pending])
        if bool(flags.all()):
            return
        first = flags.tolist().index(False)
        for _, kind, where, names in pending:
            if first < len(names):
                if kind == "value":
                    raise NonFiniteError(f"non-finite {names[first]} in {where}")
                raise NonFiniteError(f"non-finite parameter {names[first].rstrip('.')} after "
                                     f"{where}")
            first -= len(names)


def read_logged(logged: dict[str, list]) -> dict[str, list]:
    """``logged`` (per key, the values of an iteration: 0-d tensors on one device, or floats)
    with every tensor's value read in one sync, as the float ``float(t)`` gives."""
    tensors = [v for values in logged.values() for v in values if isinstance(v, torch.Tensor)]
    if not tensors:
        return logged
    read = iter(torch.stack([t.reshape(()) for t in tensors]).tolist())
    return {k: [next(read) if isinstance(v, torch.Tensor) else v for v in values]
            for k, values in logged.items()}


class TrainerState:
    """The parts of one run built from its config, the draws from its random streams, and its
    checkpoint state; :class:`~kshot_paper.trainer.KShotTrainer` runs Algorithm 1 on them."""

    def __init__(self, cfg: dict):
        validate_config(cfg)
        self.cfg = cfg
        torch.set_num_threads(cfg["torch_threads"])
        # Networks, optimizers and every update live on ``device``; the environments step on
        # the CPU. The random streams stay on the CPU (noise is drawn there and moved), so a
        # seed draws the same ε on every device and a checkpoint resumes on any device.
        self.device = resolve_device(cfg["device"])
        self.rngs = Rngs.from_seed(cfg["seed"])
        self.bench = BENCHMARKS[cfg["benchmark"]]
        self.train_tasks, self.test_tasks = meta_split(cfg["benchmark"])
        first = self._make_env()
        check_memory(cfg, first.observation_space.shape[0] + cfg["sequence_clock"],
                     first.action_space.shape[0], first.unwrapped.task_feature_dim)
        self.envs = [first] + [self._make_env() for _ in range(cfg["n_tasks"] - 1)]
        self.eval_envs = [self._make_env() for _ in range(cfg["n_eval_tasks"])]
        env = self.envs[0]
        self.obs_dim = env.observation_space.shape[0] + cfg["sequence_clock"]
        self.act_dim = env.action_space.shape[0]
        self.task_dim = env.unwrapped.task_feature_dim
        self.oracle = cfg["method"] == "oracle"
        ctx_dim = self.task_dim if self.oracle else cfg["context_dim"]
        hidden = tuple(cfg["hidden"])
        low, high = env.action_space.low, env.action_space.high
        self.action_low, self.action_high = low, high
        dev = self.device
        self.encoder = ContextEncoder(self.obs_dim, self.act_dim, cfg["context_dim"],
                                      cfg["embed_dim"], cfg["encoder_forget_bias"]).to(dev)
        # a slowly following copy of φ for the contexts of the bootstrap target (``target_encoder``)
        self.encoder_target = None
        if cfg["target_encoder"] and not self.oracle:
            self.encoder_target = copy.deepcopy(self.encoder).requires_grad_(False)
        self.policy = SquashedGaussianPolicy(self.obs_dim, ctx_dim, self.act_dim, low, high,
                                             hidden).to(dev)
        critic = TwinQNetwork if cfg["twin_q"] else QNetwork
        norm = (cfg["critic_layer_norm"], cfg["critic_dropout"])  # DroQ-style critics
        self.q_net = critic(self.obs_dim, self.act_dim, ctx_dim, hidden, *norm).to(dev)
        self.v_net = ValueNetwork(self.obs_dim, ctx_dim, hidden, *norm).to(dev)
        self.v_target = ValueNetwork(self.obs_dim, ctx_dim, hidden, *norm).to(dev)
        self.v_target.load_state_dict(self.v_net.state_dict())
        self.v_target.requires_grad_(False)
        self.policy_opt = adam(self.policy.parameters(), cfg["policy_lr"])
        self.critic_opt = adam([*self.q_net.parameters(), *self.v_net.parameters()],
                               cfg["critic_lr"])
        self.encoder_opt = adam(self.encoder.parameters(), cfg["encoder_lr"])
        # α (entropy temperature): fixed, or tuned towards a target entropy as in SAC v2
        self.log_alpha = torch.tensor(math.log(max(cfg["alpha_temp"], 1e-8)), device=dev,
                                      requires_grad=True)
        self.alpha_opt = adam([self.log_alpha], cfg["policy_lr"])
        if cfg["target_entropy"] is not None:  # per action dimension, on the [-1, 1] box
            self.entropy_target = (cfg["target_entropy"] * self.act_dim
                                   + float(torch.log(self.policy.action_scale).sum()))
        seq_len = (cfg["trials"] + 1) * cfg["horizon"]
        self.replay = SequenceReplay(cfg["replay_capacity"], seq_len, self.obs_dim,
                                     self.act_dim, self.task_dim)
        # the copies of π and φ the sampler acts with, on the host (on the CPU: the modules)
        self.host_policy, self.host_encoder = self.policy, self.encoder
        if dev.type != "cpu":
            self.use_host_copies()
        self.checks = FiniteChecks()  # the trainer's finiteness checks, read at the flushes
        self.iteration = 0
        self.env_steps = 0
        self._encoded = None  # the sequences last encoded for transition batches
        self.stage = "before iteration 1"  # where the run is, for the non-finite errors

    def _all_valid(self, batch) -> bool:
        """Whether every slot of a replay batch is a valid transition (from the host's mask
        when the batch has one: ``batch["host"]``)."""
        host = batch.get("host")
        if host is None:
            return bool(batch["mask"].all())
        return host_read(host["mask"].all(), "item")

    def _valid_slots(self, batch):
        """Where a replay batch's valid transitions are, to gather them: the ``(b, t)`` indices
        of its mask's true slots, found on the host and moved (a device's boolean mask would be
        read to find them), or the mask itself for a batch without ``batch["host"]``."""
        host = batch.get("host")
        if host is None:
            return batch["mask"]
        return tuple(to_device({"slots": host["mask"].nonzero()}, self.device)["slots"].unbind(1))

    @staticmethod
    def encode(encoder: ContextEncoder, batch) -> torch.Tensor:
        """``encoder.sequence`` of a replay batch, with its lengths from the host if it has
        them there (``batch["host"]``): then the LSTM reads no value of the device."""
        host = batch.get("host")
        return encoder.sequence(batch["obs"], batch["act"], batch["rew"], batch["next_obs"],
                                batch["lengths"], host_lengths=None if host is None
                                else host_read(host["lengths"]))

    def _at(self, what: str) -> str:
        return f"{what} ({self.stage})"

    def _make_env(self):
        return make_env(self.cfg["benchmark"], horizon=self.cfg["horizon"],
                        disable_env_checker=True, **self.cfg["env_kwargs"])

    def use_host_copies(self) -> None:
        """Act with copies of π and φ on the host, refreshed by :meth:`refresh_host_copies`:
        what a run on a GPU does. (On the CPU the sync counter takes this path to count the
        transfers of the weights a GPU run makes; it computes the same numbers.)"""
        self.host_policy = copy.deepcopy(self.policy).cpu().requires_grad_(False)
        self.host_encoder = copy.deepcopy(self.encoder).cpu().requires_grad_(False)

    def refresh_host_copies(self) -> None:
        """θ and φ into the host copies the sampler acts with: one transfer (none on the CPU,
        where the copies are the modules)."""
        if self.host_policy is self.policy:
            return
        pairs = [(h, p) for host, module in ((self.host_policy, self.policy),
                                            (self.host_encoder, self.encoder))
                 for h, p in zip(host.parameters(), module.parameters(), strict=True)]
        with torch.no_grad():
            for (h, _), v in zip(pairs, to_host([p for _, p in pairs]), strict=True):
                h.copy_(v)

    # -- draws from the random streams -------------------------------------------------------
    def _noise(self, n: int) -> torch.Tensor:
        """The ε of one step of the sampler, on the host where it acts."""
        return torch.randn(n, self.act_dim, generator=self.rngs.torch)

    def _batch_noise(self, batch) -> torch.Tensor:
        """N(0, I) noise for every slot of a replay batch: drawn for sequences of the replay's
        full length and cut to the batch's, so that cutting a batch to its longest sequence
        (:meth:`SequenceReplay.sample`) leaves every draw where it was."""
        b, t, a = batch["act"].shape
        full = torch.randn(b, self.replay.max_len, a, generator=self.rngs.torch)
        return to_device({"eps": full[:, :t]}, self.device)["eps"]

    def _seeds(self, episodes: int, n: int) -> np.ndarray:
        return self.rngs.np.integers(0, 2**31 - 1, size=(episodes, n))

    # -- checkpoints -------------------------------------------------------------------------
    def state_dict(self) -> dict:
        """Every part a checkpoint saves (after the pending finiteness checks: a state with a
        NaN in it is refused by its :class:`NonFiniteError`)."""
        self.checks.flush()
        return {
            "iteration": self.iteration, "env_steps": self.env_steps,
            "encoder": self.encoder.state_dict(), "policy": self.policy.state_dict(),
            "q_net": self.q_net.state_dict(), "v_net": self.v_net.state_dict(),
            "v_target": self.v_target.state_dict(),
            "policy_opt": self.policy_opt.state_dict(), "critic_opt": self.critic_opt.state_dict(),
            "encoder_opt": self.encoder_opt.state_dict(),
            "log_alpha": self.log_alpha.detach().clone(), "alpha_opt": self.alpha_opt.state_dict(),
            "replay": self.replay.state_dict(), "rngs": self.rngs.state_dict(),
            **({"encoder_target": self.encoder_target.state_dict()}
               if self.encoder_target is not None else {}),
        }

    def load_state_dict(self, s: dict) -> None:
        self.iteration, self.env_steps = s["iteration"], s["env_steps"]
        for name in ("encoder", "policy", "q_net", "v_net", "v_target", "policy_opt",
                     "critic_opt", "encoder_opt", "replay", "rngs"):
            getattr(self, name).load_state_dict(s[name])
        if self.encoder_target is not None:
            self.encoder_target.load_state_dict(s["encoder_target"])
        with torch.no_grad():
            self.log_alpha.copy_(s["log_alpha"])
        self.alpha_opt.load_state_dict(s["alpha_opt"])
