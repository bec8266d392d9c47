"""Ant running forward or backward per task: PEARL's ``ant_dir`` (forward/backward variant).

Gymnasium's Ant-v5 (same model, dt = 5 × 0.01 = 0.05, same reset noise, same health rule) with
PEARL's (Rakelly et al., 2019) reward and observation. Task θ ∈ {0, π}:

    r = (Δxy/dt)·(cos θ, sin θ) − 0.5‖a‖² − c·‖clip(cfrc_ext, −1, 1)‖² + 1·[healthy],

Δxy the torso's displacement over the step (qpos[0:2], the free joint's position, which is the
torso's origin), a the action as given, healthy ⇔ the state is finite and the torso height
qpos[2] ∈ [0.2, 1.0]. The episode terminates as soon as it is not healthy; otherwise it is
truncated after 200 steps.

Details that differ from PEARL, and why:

- Contact cost weight c, default 0. PEARL wrote c = 0.5·1e-3 on clipped external contact forces,
  but under MuJoCo 2.0 with mujoco-py ``cfrc_ext`` stayed zero (it is only filled by
  ``mj_rnePostConstraint``, which mujoco-py did not call), so PEARL's runs, and the MAML and
  ProMP curves that the paper takes from PEARL, had no contact term. c = 0 reproduces that
  reward; ``contact_cost_weight=5e-4`` gives the written one (Ant-v5's default), on forces that
  MuJoCo now does compute.
- Velocity from qpos, not from ``data.xpos`` (PEARL and Ant-v5): after ``mj_step`` xpos holds
  the kinematics MuJoCo last evaluated, here at the last stage of the Ant's RK4 integrator, not
  at the final state; their velocity is off the actual displacement by about 0.003 m/s (mean
  over random actions). Ours is the displacement over exactly this step.
- The healthy reward 1 is paid on healthy steps only (Ant-v5), PEARL paid it also on the step
  that terminates the episode: one step's difference.

Observation (27,), float64: qpos[2:] (13) and qvel (14), no contact forces (PEARL's
``AntEnv._get_obs``; Ant-v5 with ``include_cfrc_ext_in_observation=False``).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from gymnasium import utils
from gymnasium.envs.mujoco.ant_v5 import AntEnv

from kshot_paper.envs.tasks import Task, TaskEnvMixin, real_number, task_value

CTRL_COST_WEIGHT = 0.5
CONTACT_COST_WEIGHT = 0.0  # see the module docstring
HEALTHY_REWARD = 1.0
HEALTHY_Z_RANGE = (0.2, 1.0)
ANGLES = (0.0, math.pi)  # forward, backward


class AntRandDirEnv(TaskEnvMixin, AntEnv):
    """``kshot_paper/AntRandDir-v0``: run along θ ∈ {0, π} (see the module docstring).

    Task ``{"angle": θ}``, drawn uniformly among 0 (forward, +x) and π (backward); features
    (cos θ, sin θ). ``info``: "x_position", "y_position", "x_velocity", "y_velocity",
    "reward_forward", "reward_ctrl", "reward_contact", "reward_healthy" (the four terms sum to
    the reward).

    Args:
        task: the initial task (default: angle 0).
        contact_cost_weight: c of the contact cost (default 0, see the module docstring).
        ctrl_cost_weight, healthy_reward, healthy_z_range, reset_noise_scale: as in Ant-v5, with
            PEARL's values as defaults.
    """

    task_feature_dim = 2
    default_task = {"angle": 0.0}

    def __init__(self, task: Task | None = None, contact_cost_weight: float = CONTACT_COST_WEIGHT,
                 ctrl_cost_weight: float = CTRL_COST_WEIGHT,
                 healthy_reward: float = HEALTHY_REWARD,
                 healthy_z_range: tuple[float, float] = HEALTHY_Z_RANGE,
                 reset_noise_scale: float = 0.1, **kwargs: Any):
        super().__init__(contact_cost_weight=contact_cost_weight,
                         ctrl_cost_weight=ctrl_cost_weight, healthy_reward=healthy_reward,
                         healthy_z_range=healthy_z_range, reset_noise_scale=reset_noise_scale,
                         terminate_when_unhealthy=True, include_cfrc_ext_in_observation=False,
                         exclude_current_positions_from_observation=True, **kwargs)
        # After AntEnv's own EzPickle call, so that pickling rebuilds *this* class.
        utils.EzPickle.__init__(self, task, contact_cost_weight, ctrl_cost_weight, healthy_reward,
                                healthy_z_range, reset_noise_scale, **kwargs)
        assert self.observation_space.shape == (27,)
        self._set_task(task)

    # -- tasks -------------------------------------------------------------------------------

    def check_task(self, task: Task) -> Task:
        value = task_value(task, "angle", "AntRandDir", {"angle": math.pi})
        angle = real_number(value)
        for allowed in ANGLES:
            if angle is not None and math.isclose(angle, allowed, abs_tol=1e-9):
                return {"angle": allowed}
        raise ValueError(f"AntRandDir: task['angle'] = {value!r} is not allowed; the direction "
                         "is the angle 0 (forward) or math.pi (backward), in radians")

    def all_tasks(self) -> list[Task]:
        return [{"angle": angle} for angle in ANGLES]

    def _draw_tasks(self, n: int, rng: np.random.Generator) -> list[Task]:
        return [{"angle": ANGLES[i]} for i in rng.integers(len(ANGLES), size=n)]

    def _features(self, task: Task) -> list[float]:
        return [math.cos(task["angle"]), math.sin(task["angle"])]

    def _use_task(self, task: Task) -> None:
        self._direction = np.array([math.cos(task["angle"]), math.sin(task["angle"])])

    def control_cost(self, action) -> float:
        """0.5‖a‖², in float64 (Ant-v5 sums the float32 action in float32)."""
        return self._ctrl_cost_weight * float(np.square(np.asarray(action, np.float64)).sum())

    @property
    def contact_cost(self) -> float:
        """c·‖clip(cfrc_ext, −1, 1)‖² over all bodies, as PEARL and Ant-v5."""
        return self._contact_cost_weight * float(np.square(self.contact_forces).sum())

    # -- dynamics ----------------------------------------------------------------------------

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        self._apply_reset_options(options)
        return super().reset(seed=seed)

    def step(self, action):
        # MuJoCo clamps the controls to their range; the control cost is of what it applies
        # (an action of 1e200 would cost inf)
        action = np.clip(self._checked_action(action), self.action_space.low,
                         self.action_space.high)
        xy_before = self.data.qpos[0:2].copy()
        self.do_simulation(action, self.frame_skip)
        xy_after = self.data.qpos[0:2]
        xy_velocity = (xy_after - xy_before) / self.dt
        forward_reward = float(xy_velocity @ self._direction)
        healthy = bool(self.is_healthy)
        terms = {"reward_forward": forward_reward,
                 "reward_ctrl": -self.control_cost(action),
                 # Skipped at weight 0: the clip and sum over all bodies' forces cost a few µs.
                 "reward_contact": -self.contact_cost if self._contact_cost_weight else 0.0,
                 "reward_healthy": self._healthy_reward if healthy else 0.0}
        reward = sum(terms.values())
        info = {"x_position": float(xy_after[0]), "y_position": float(xy_after[1]),
                "x_velocity": float(xy_velocity[0]), "y_velocity": float(xy_velocity[1]),
                **terms}
        if self.render_mode == "human":
            self.render()
        return self._get_obs(), reward, not healthy, False, info
