"""The paper's four benchmarks (section 5.1) as gymnasium environments.

Importing ``kshot_paper`` registers them, so ``gymnasium.make(env_id)`` works:

| benchmark     | env_id                                  | horizon | task                 |
| ------------- | --------------------------------------- | ------- | -------------------- |
| ``nav2d``       | ``kshot_paper/Navigation2D-v0``           | 100     | ``{"goal": [±2, ±2]}`` |
| ``cheetah_dir`` | ``kshot_paper/HalfCheetahForwardBack-v0`` | 200     | ``{"direction": ±1}``  |
| ``cheetah_vel`` | ``kshot_paper/HalfCheetahRandVel-v0``     | 200     | ``{"velocity": v}``    |
| ``ant_dir``     | ``kshot_paper/AntRandDir-v0``             | 200     | ``{"angle": 0 or π}``  |

The task interface (``sample_tasks``, ``reset(options={"task": ...})``, ``task``,
``task_features``...) is described in ``kshot_paper.envs.tasks``; a new benchmark is an
environment module plus a row of ``BENCHMARKS``.
"""

import gymnasium as gym

from kshot_paper.envs.ant import AntRandDirEnv
from kshot_paper.envs.cheetah import HalfCheetahForwardBackEnv, HalfCheetahRandVelEnv
from kshot_paper.envs.nav2d import (
    Navigation2DEnv,
    corner_reward,
    entry_distance,
    loophole_return,
    loophole_upper_bound,
    max_score,
)
from kshot_paper.envs.tasks import BENCHMARKS, Benchmark, TaskEnvMixin, make_env, meta_split

__all__ = [
    "BENCHMARKS",
    "AntRandDirEnv",
    "Benchmark",
    "HalfCheetahForwardBackEnv",
    "HalfCheetahRandVelEnv",
    "Navigation2DEnv",
    "TaskEnvMixin",
    "corner_reward",
    "entry_distance",
    "loophole_return",
    "loophole_upper_bound",
    "make_env",
    "max_score",
    "meta_split",
    "register_all",
]


def register_all() -> None:
    """Register the benchmark ids with gymnasium (idempotent).

    Each episode ends by TimeLimit truncation after the benchmark's horizon; only the Ant's
    unhealthy state terminates one.
    """
    for benchmark in BENCHMARKS.values():
        if benchmark.env_id not in gym.registry:
            gym.register(benchmark.env_id, entry_point=benchmark.entry_point,
                         max_episode_steps=benchmark.horizon)
