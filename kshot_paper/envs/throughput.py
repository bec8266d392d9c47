"""Steps per second of each benchmark next to the bare gymnasium env it is built on.

    python -m kshot_paper.envs.throughput [--seconds 1.0]

Each env is made as the trainer makes it, ``gymnasium.make(env_id, disable_env_checker=True)``
(so with the TimeLimit and order-enforcing wrappers), reset whenever an episode ends (ours after
100 or 200 steps, the base envs after 1000) and stepped with actions drawn beforehand: the
numbers are ``env.step`` plus the resets, on one core.
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import numpy as np

import kshot_paper  # noqa: F401  (registers the benchmarks)
from kshot_paper.envs.tasks import BENCHMARKS

BASE_ENVS = {  # benchmark -> (bare gymnasium id, kwargs); nav2d has no base env
    "nav2d": None,
    "cheetah_dir": ("HalfCheetah-v5", {}),
    "cheetah_vel": ("HalfCheetah-v5", {}),
    "ant_dir": ("Ant-v5", {"include_cfrc_ext_in_observation": False}),
}


def steps_per_second(env: gym.Env, seconds: float = 1.0, seed: int = 0) -> float:
    """``env.step`` calls per second over about ``seconds`` of stepping (resets included)."""
    space = env.action_space
    actions = np.random.default_rng(seed).uniform(space.low, space.high, size=(4096, *space.shape))
    actions = actions.astype(space.dtype)
    env.reset(seed=seed)
    steps, start = 0, time.perf_counter()
    deadline = start + seconds
    while True:
        for a in actions:
            _, _, terminated, truncated, _ = env.step(a)
            if terminated or truncated:
                env.reset()
        steps += len(actions)
        if time.perf_counter() >= deadline:
            return steps / (time.perf_counter() - start)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=1.0, help="time per measurement")
    args = parser.parse_args(argv)
    print(f"{'benchmark':<12} {'env_id':<40} {'steps/s':>9}   {'base env':<14} {'steps/s':>9}")
    for name, bench in BENCHMARKS.items():
        ours = steps_per_second(gym.make(bench.env_id, disable_env_checker=True), args.seconds)
        line = f"{name:<12} {bench.env_id:<40} {ours:>9,.0f}"
        if BASE_ENVS[name] is not None:
            base_id, kwargs = BASE_ENVS[name]
            base = steps_per_second(gym.make(base_id, disable_env_checker=True, **kwargs),
                                    args.seconds)
            line += f"   {base_id:<14} {base:>9,.0f}"
        print(line, flush=True)


if __name__ == "__main__":
    main()
