"""The config's rules: what every key allows, and the checks that refuse a bad config before
any work (unknown keys, bad values, env_kwargs the environment does not take, sizes that do not
fit the machine). Below both :mod:`kshot_paper.config` and :mod:`kshot_paper.trainer`, and
light: reading a config or a record does not import torch.
"""

from __future__ import annotations

import difflib
import math
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from kshot_paper.envs.tasks import BENCHMARKS


class ConfigError(ValueError):
    """A config value is not allowed; the message names the key, the value and what is allowed.

    ``key``: the config key at fault (``None`` where no single key is).
    """

    def __init__(self, message: str, key: str | None = None):
        super().__init__(message)
        self.key = key


@dataclass(frozen=True)
class Rule:
    """What one config key allows: ``ok(value)`` and the words that say it (``allowed``)."""

    allowed: str
    ok: Callable[[object], bool]


def _integer(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _number(v) -> bool:  # a bool is not a number
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


def _choice(*values) -> Rule:
    return Rule(f"choose one of {list(values)}", lambda v: isinstance(v, str) and v in values)


def _int_at_least(low: int, none: bool = False) -> Rule:
    words = f"it must be an integer >= {low}"
    return Rule(f"{words} or None" if none else words,
                lambda v: (none and v is None) or (_integer(v) and v >= low))


def _number_in(low: float, high: float = math.inf) -> Rule:
    words = (f"it must be a finite number >= {low:g}" if high == math.inf
             else f"it must be a number in [{low:g}, {high:g}]")
    return Rule(words, lambda v: _number(v) and low <= v <= high)


_FLAG = Rule("it must be true or false", lambda v: isinstance(v, bool))
_PATH = Rule("give a path (a string) or None", lambda v: v is None or (isinstance(v, str) and v))
PRESET_NAMES = ("smoke", "quick", "paper", "long", "strong")


@dataclass(frozen=True)
class Adaptation:
    """What the package says about one ``adaptation`` value, torch-free (its estimator's
    objectives are in :data:`kshot_paper.adaptation.ESTIMATORS`): the K-shot method's label in
    figures, its short label in the README's tables, the method name a sweep gives it, and the
    preset key of its own step size (None: it takes no step; a preset without the key gives
    ``inner_lr``)."""

    label: str
    short: str
    sweep_name: str
    step_size_key: str | None


#: every ``adaptation``, in the tables' row order
ADAPTATIONS: dict[str, Adaptation] = {
    "reparam": Adaptation("K-shot (reparam, eq. 17)", "K-shot (eq. 17)", "kshot", "inner_lr"),
    "score": Adaptation("score function (eq. 12)", "score function (eq. 12)", "score",
                        "score_inner_lr"),
    "none": Adaptation("context only (no adaptation)", "context only", "none", None),
}
SEED_LIMIT = 2**32  # sacred seeds numpy's global generator, which takes [0, 2**32)

# Every key of the sacred config (kshot_paper/config.py) and what it allows; validate_config
# walks this table, and a test keeps it and the config's keys in step.
CONFIG_RULES: dict[str, Rule] = {
    "benchmark": _choice(*BENCHMARKS),
    "preset": Rule(f"choose one of {list(PRESET_NAMES)}, or None (Algorithm 1 as printed at "
                   "the default sizes)", lambda v: v is None or (isinstance(v, str)
                                                              and v in PRESET_NAMES)),
    "seed": Rule("it must be an integer in [0, 2**32 - 1]",
                 lambda v: _integer(v) and 0 <= v < SEED_LIMIT),
    "method": _choice("kshot", "oracle", "random"),
    "adaptation": _choice(*ADAPTATIONS),
    "outer_estimator": _choice("critic", "reinforce"),
    "first_order": _FLAG,
    **dict.fromkeys(("trials", "horizon", "n_tasks", "n_iterations", "critic_updates",
                     "batch_sequences", "replay_capacity", "eval_every", "n_eval_tasks",
                     "checkpoint_every", "context_dim", "embed_dim", "torch_threads",
                     "encoder_every"), _int_at_least(1)),
    **dict.fromkeys(("replay_meta_updates", "batch_transitions"), _int_at_least(0)),
    "max_env_steps": _int_at_least(1, none=True),
    **dict.fromkeys(("inner_lr", "alpha_temp", "policy_lr", "critic_lr", "encoder_lr",
                     "max_grad_norm", "explore_weight", "reward_scale"), _number_in(0.0)),
    "gamma": _number_in(0.0, 1.0),
    "critic_dropout": _number_in(0.0, 0.9),
    "delta": _number_in(0.0, 1.0),
    "target_entropy": Rule("give a finite number (entropy per action dimension on the "
                           "[-1, 1] box) or None", lambda v: v is None or _number(v)),
    "encoder_forget_bias": Rule("it must be a finite number", _number),
    "hidden": Rule("give a list of positive widths",
                   lambda v: isinstance(v, list | tuple) and len(v) > 0
                   and all(_integer(h) and h >= 1 for h in v)),
    **dict.fromkeys(("twin_q", "bootstrap_across_episodes", "finite_horizon", "sequence_clock",
                     "target_encoder", "critic_layer_norm", "eval_deterministic",
                     "progress"), _FLAG),
    "checkpoint_dir": _PATH,
    "resume": _PATH,
    "env_kwargs": Rule("give a dict", lambda v: isinstance(v, dict)),
    "device": _choice("cpu", "cuda", "auto"),
}


def config_error(key: str, value) -> ConfigError:
    """The error for one bad entry: key, value and what is allowed (or the nearest key)."""
    if key not in CONFIG_RULES:
        near = difflib.get_close_matches(key, CONFIG_RULES, n=1)
        hint = f"did you mean {near[0]!r}? " if near else ""
        return ConfigError(f"{key}={value!r} is not allowed: {key!r} is not a config key; "
                           f"{hint}the keys are {sorted(CONFIG_RULES)}", key)
    return ConfigError(f"{key}={value!r} is not allowed; {CONFIG_RULES[key].allowed}", key)


def check_keys_and_seed(cfg: dict) -> None:
    """The checks sacred would otherwise fail on with its own errors: unknown keys, the seed."""
    for key in cfg:
        if key not in CONFIG_RULES:
            raise config_error(key, cfg[key])
    if "seed" in cfg and not CONFIG_RULES["seed"].ok(cfg["seed"]):
        raise config_error("seed", cfg["seed"])


def validate_config(cfg: dict) -> None:
    """Reject a bad config before any work starts (one error naming key, value and allowed)."""
    check_keys_and_seed(cfg)
    for key, rule in CONFIG_RULES.items():
        if key in cfg and not rule.ok(cfg[key]):
            raise config_error(key, cfg[key])
    if cfg["env_kwargs"]:
        check_env_kwargs(cfg["benchmark"], cfg["env_kwargs"])
    if cfg["method"] != "kshot" and cfg["adaptation"] != "none":
        raise ConfigError(f"adaptation={cfg['adaptation']!r} is not allowed with "
                          f"method={cfg['method']!r}; the references use adaptation='none'",
                          "adaptation")


def check_env_kwargs(benchmark: str, kwargs: dict) -> None:
    """Refuse an ``env_kwargs`` key the benchmark's environment does not take, naming the
    ones it does (``horizon`` is the config's own key)."""
    import importlib
    import inspect

    module, _, name = BENCHMARKS[benchmark].entry_point.partition(":")
    params = inspect.signature(getattr(importlib.import_module(module), name)).parameters
    takes = sorted(p for p, v in params.items() if p != "horizon"
                   and v.kind in (v.POSITIONAL_OR_KEYWORD, v.KEYWORD_ONLY))
    unknown = sorted(set(kwargs) - set(takes))
    if unknown or "horizon" in kwargs:
        raise ConfigError(f"env_kwargs={kwargs!r} is not allowed; {benchmark}'s environment "
                          f"takes {takes} (the episode length is the config's horizon)",
                          "env_kwargs")


def memory_estimate(cfg: dict, obs_dim: int, act_dim: int, task_dim: int) -> dict[str, float]:
    """Bytes the config's sizes will need at most, per part (named by the keys that size it):
    the replay buffer once full, the networks with their gradients and Adam's two moments, the
    environments, and one critic batch's activations. Rough (within a small factor), meant to
    refuse sizes that cannot fit before anything is allocated, not to predict a run's peak."""
    max_len = (cfg["trials"] + 1) * cfg["horizon"]
    per_slot = (2 * obs_dim + act_dim + 1) * 4 + 3
    widths = list(cfg["hidden"])
    ctx = cfg["context_dim"]

    def mlp(n_in: int, n_out: int) -> int:
        sizes = [n_in, *widths, n_out]
        return sum(a * b + b for a, b in zip(sizes[:-1], sizes[1:], strict=True))

    embed = cfg["embed_dim"]
    params = (mlp(obs_dim + ctx, 2 * act_dim)  # π
              + (2 + 2 * cfg["twin_q"]) * mlp(obs_dim + ctx + act_dim, 1)  # Q (and target)
              + 2 * mlp(obs_dim + ctx, 1)  # V and V̂
              + 2 * (embed * (2 * obs_dim + act_dim + 1) + 4 * ctx * (embed + ctx)))  # φ, φ̂
    rows = cfg["batch_transitions"] or cfg["batch_sequences"] * max_len
    env_bytes = 2**21 if cfg["benchmark"] != "nav2d" else 2**14
    env_rollout = env_bytes + max_len * per_slot * 4
    return {
        "replay_capacity × (trials + 1) × horizon (the replay buffer, full)":
            cfg["replay_capacity"] * (max_len * per_slot + task_dim * 4),
        "hidden, context_dim, embed_dim (the networks and Adam's state)": params * 4 * 4,
        "n_tasks + n_eval_tasks (environments and their rollouts)":
            (cfg["n_tasks"] + cfg["n_eval_tasks"]) * env_rollout,
        "batch_sequences, batch_transitions, hidden (a critic batch's activations)":
            cfg["batch_sequences"] * max_len * (per_slot + 8 * ctx)
            + rows * sum(widths) * 4 * 16,
    }


def available_memory() -> float:
    """Bytes this machine can still give (Linux's MemAvailable; else its physical memory)."""
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return float(line.split()[1]) * 1024
    except OSError:
        pass
    return float(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"))


def check_memory(cfg: dict, obs_dim: int, act_dim: int, task_dim: int) -> None:
    """Refuse sizes whose :func:`memory_estimate` exceeds the memory available, naming the part
    that needs the most and the keys that size it, before anything large is allocated."""
    need = memory_estimate(cfg, obs_dim, act_dim, task_dim)
    total, have = sum(need.values()), available_memory()
    if total > have:
        part = max(need, key=need.get)
        key = part.split()[0].rstrip(",")
        raise ConfigError(f"these sizes do not fit: they need about {total / 2**30:.3g} GiB, "
                          f"{need[part] / 2**30:.3g} GiB of it for {part}, and this machine "
                          f"has {have / 2**30:.3g} GiB available", key)
