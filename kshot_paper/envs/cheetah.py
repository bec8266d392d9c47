"""HalfCheetah with a running direction or a target velocity per task: PEARL's cheetah benchmarks.

Both are gymnasium's HalfCheetah-v5 (same model, dt = 5 × 0.01 = 0.05, same reset noise) with
PEARL's (Rakelly et al., 2019) rewards and observation:

- ``kshot_paper/HalfCheetahForwardBack-v0`` (PEARL's ``half_cheetah_dir``): task d ∈ {−1, +1},

      r = d·v_x − 0.05‖a‖²;

- ``kshot_paper/HalfCheetahRandVel-v0`` (PEARL's ``half_cheetah_vel``): task v* ~ U(0, 3),

      r = −|v_x − v*| − 0.05‖a‖²;

with v_x = (x' − x)/dt the torso's velocity over the step (x = qpos[0], the root slide joint,
is the torso's x) and a the action as given (MuJoCo clips controls to [-1, 1] itself). The weight
0.05 is PEARL's 0.5·1e-1.

Observation (20,), float64: qpos[1:] (8), qvel (9) and the torso's xyz position (3), PEARL's
``HalfCheetahEnv._get_obs``. PEARL read the torso position from ``data.xpos``, which MuJoCo last
computed before the final substep; here the kinematics are recomputed after the step, so it is
the position now (x equals qpos[0]). Episodes: 200 steps, truncated, never terminated.
"""

from __future__ import annotations

from typing import Any

import mujoco
import numpy as np
from gymnasium import utils
from gymnasium.envs.mujoco.half_cheetah_v5 import HalfCheetahEnv
from gymnasium.spaces import Box

from kshot_paper.envs.tasks import Task, TaskEnvMixin, real_number, task_value

CTRL_COST_WEIGHT = 0.05  # PEARL: 0.5 * 1e-1
MAX_VELOCITY = 3.0  # v* ~ U(0, 3)


class _HalfCheetahTaskEnv(TaskEnvMixin, HalfCheetahEnv):
    """HalfCheetah-v5 with PEARL's 20-dim observation; subclasses define the task and its reward.

    ``info``: "x_position", "x_velocity", "reward_ctrl" (= −0.05‖a‖²) and the task's term.
    """

    def __init__(self, task: Task | None = None, ctrl_cost_weight: float = CTRL_COST_WEIGHT,
                 reset_noise_scale: float = 0.1, **kwargs: Any):
        super().__init__(ctrl_cost_weight=ctrl_cost_weight, reset_noise_scale=reset_noise_scale,
                         exclude_current_positions_from_observation=True, **kwargs)
        # After HalfCheetahEnv's own EzPickle call, so that pickling rebuilds *this* class.
        utils.EzPickle.__init__(self, task, ctrl_cost_weight, reset_noise_scale, **kwargs)
        self.observation_space = Box(low=-np.inf, high=np.inf, shape=(20,), dtype=np.float64)
        self.observation_structure = {"skipped_qpos": 1, "qpos": 8, "qvel": 9, "torso_xyz": 3}
        self._torso = self.model.body("torso").id
        self._set_task(task)

    def _get_obs(self) -> np.ndarray:
        return np.concatenate((self.data.qpos[1:], self.data.qvel, self.data.xpos[self._torso]))

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        self._apply_reset_options(options)
        return super().reset(seed=seed)

    def _task_reward(self, x_velocity: float) -> tuple[float, dict[str, float]]:
        raise NotImplementedError

    def control_cost(self, action) -> float:
        """0.05‖a‖², in float64 (HalfCheetah-v5 sums the float32 action in float32)."""
        return self._ctrl_cost_weight * float(np.square(np.asarray(action, np.float64)).sum())

    def step(self, action):
        # MuJoCo clamps the controls to their range; the control cost is of what it applies
        # (an action of 1e200 would cost inf)
        action = np.clip(self._checked_action(action), self.action_space.low,
                         self.action_space.high)
        x_before = self.data.qpos[0]
        self.do_simulation(action, self.frame_skip)
        mujoco.mj_kinematics(self.model, self.data)  # xpos of now, not of the last substep
        x_after = self.data.qpos[0]
        x_velocity = float((x_after - x_before) / self.dt)
        task_reward, task_info = self._task_reward(x_velocity)
        ctrl_cost = self.control_cost(action)
        info = {"x_position": float(x_after), "x_velocity": x_velocity, **task_info,
                "reward_ctrl": -ctrl_cost}
        if self.render_mode == "human":
            self.render()
        return self._get_obs(), task_reward - ctrl_cost, False, False, info


class HalfCheetahForwardBackEnv(_HalfCheetahTaskEnv):
    """``kshot_paper/HalfCheetahForwardBack-v0``: r = d·v_x − 0.05‖a‖² (PEARL's half_cheetah_dir).

    Task ``{"direction": d}``, d ∈ {−1, +1} (backward, forward), drawn uniformly; feature (d,).
    ``info["reward_forward"]`` = d·v_x.
    """

    task_feature_dim = 1
    default_task = {"direction": 1}

    def check_task(self, task: Task) -> Task:
        value = task_value(task, "direction", "HalfCheetahForwardBack", {"direction": -1})
        if real_number(value) not in (-1.0, 1.0):
            raise ValueError(f"HalfCheetahForwardBack: task['direction'] = {value!r} is not "
                             "allowed; the direction is -1 (backward) or +1 (forward)")
        return {"direction": int(value)}

    def all_tasks(self) -> list[Task]:
        return [{"direction": -1}, {"direction": 1}]

    def _draw_tasks(self, n: int, rng: np.random.Generator) -> list[Task]:
        return [{"direction": int(d)} for d in rng.choice((-1, 1), size=n)]

    def _features(self, task: Task) -> list[float]:
        return [float(task["direction"])]

    def _use_task(self, task: Task) -> None:
        self._direction = float(task["direction"])

    def _task_reward(self, x_velocity: float) -> tuple[float, dict[str, float]]:
        forward = self._direction * x_velocity
        return forward, {"reward_forward": forward}


class HalfCheetahRandVelEnv(_HalfCheetahTaskEnv):
    """``kshot_paper/HalfCheetahRandVel-v0``: r = −|v_x − v*| − 0.05‖a‖² (PEARL's half_cheetah_vel).

    Task ``{"velocity": v*}``, v* ~ U(0, 3) (any v* in [0, 3] is accepted); feature (v*/3,).
    ``info["reward_velocity"]`` = −|v_x − v*|.
    """

    task_feature_dim = 1
    default_task = {"velocity": 1.5}

    def check_task(self, task: Task) -> Task:
        value = task_value(task, "velocity", "HalfCheetahRandVel", {"velocity": 1.37})
        velocity = real_number(value)
        if velocity is None or not 0.0 <= velocity <= MAX_VELOCITY:
            raise ValueError(f"HalfCheetahRandVel: task['velocity'] = {value!r} is not allowed; "
                             f"the target velocity is a number in [0, {MAX_VELOCITY:g}]")
        return {"velocity": velocity}

    def _draw_tasks(self, n: int, rng: np.random.Generator) -> list[Task]:
        return [{"velocity": float(v)} for v in rng.uniform(0.0, MAX_VELOCITY, size=n)]

    def _features(self, task: Task) -> list[float]:
        return [task["velocity"] / MAX_VELOCITY]

    def _use_task(self, task: Task) -> None:
        self._target_velocity = task["velocity"]

    def _task_reward(self, x_velocity: float) -> tuple[float, dict[str, float]]:
        velocity_reward = -abs(x_velocity - self._target_velocity)
        return velocity_reward, {"reward_velocity": velocity_reward}
