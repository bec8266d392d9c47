"""The MuJoCo benchmarks: PEARL's rewards recomputed from qpos, observations, episode ends."""

import subprocess
import sys
from collections import namedtuple

import gymnasium as gym
import numpy as np
import pytest

import kshot_paper  # noqa: F401  (registers the environments)

DIR, VEL, ANT = ("kshot_paper/HalfCheetahForwardBack-v0", "kshot_paper/HalfCheetahRandVel-v0",
                 "kshot_paper/AntRandDir-v0")
DT = 0.05
Step = namedtuple("Step", "task before after a reward terminated info cfrc_ext")


def random_rollouts(env_id, episodes=4, steps=60, **kwargs):
    """Steps of random rollouts of random tasks, with the simulator's state around each."""
    env = gym.make(env_id, **kwargs)
    rng = np.random.default_rng(0)
    env.action_space.seed(0)
    for episode, task in enumerate(env.unwrapped.sample_tasks(episodes, rng)):
        env.reset(seed=episode, options={"task": task})
        data = env.unwrapped.data
        for _ in range(steps):
            before = data.qpos.copy()
            action = env.action_space.sample()
            _, reward, terminated, truncated, info = env.step(action)
            yield Step(task, before, data.qpos.copy(), action.astype(np.float64), reward,
                       terminated, info, data.cfrc_ext.copy())
            if terminated or truncated:
                break


def test_cheetah_forward_back_reward_is_direction_times_velocity_minus_control():
    for task, before, after, a, reward, terminated, info, _ in random_rollouts(DIR):
        v = (after[0] - before[0]) / DT
        assert reward == pytest.approx(task["direction"] * v - 0.05 * a @ a, abs=1e-9)
        assert info["reward_forward"] == pytest.approx(task["direction"] * v, abs=1e-9)
        assert info["reward_ctrl"] == pytest.approx(-0.05 * a @ a, abs=1e-12)
        assert info["x_velocity"] == pytest.approx(v, abs=1e-9)
        assert info["x_position"] == after[0]
        assert not terminated


def test_cheetah_rand_vel_reward_is_minus_velocity_error_minus_control():
    for task, before, after, a, reward, terminated, info, _ in random_rollouts(VEL):
        v = (after[0] - before[0]) / DT
        assert reward == pytest.approx(-abs(v - task["velocity"]) - 0.05 * a @ a, abs=1e-9)
        assert info["reward_velocity"] == pytest.approx(-abs(v - task["velocity"]), abs=1e-9)
        assert reward == pytest.approx(info["reward_velocity"] + info["reward_ctrl"], abs=1e-12)
        assert not terminated


@pytest.mark.parametrize("contact_cost_weight", [0.0, 5e-4])
def test_ant_reward_is_directed_velocity_minus_costs_plus_healthy(contact_cost_weight):
    env_kwargs = {"contact_cost_weight": contact_cost_weight}
    contact_terms = []
    for step in random_rollouts(ANT, **env_kwargs):
        task, before, after, a, reward, terminated, info, cfrc_ext = step
        direction = np.array([np.cos(task["angle"]), np.sin(task["angle"])])
        forward = (after[:2] - before[:2]) / DT @ direction
        healthy = 0.2 <= after[2] <= 1.0
        # External contact forces on every body, clipped to ±1, as PEARL and Ant-v5.
        contact = contact_cost_weight * np.sum(np.clip(cfrc_ext, -1, 1) ** 2)
        expected = forward - 0.5 * a @ a - contact + 1.0 * healthy
        assert reward == pytest.approx(expected, abs=1e-9)
        assert info["reward_forward"] == pytest.approx(forward, abs=1e-9)
        assert info["reward_healthy"] == float(healthy)
        assert info["reward_contact"] == pytest.approx(-contact, abs=1e-12)
        parts = ("reward_forward", "reward_ctrl", "reward_contact", "reward_healthy")
        assert reward == pytest.approx(sum(info[k] for k in parts), abs=1e-12)
        assert terminated == (not healthy)
        contact_terms.append(info["reward_contact"])
    if contact_cost_weight:
        assert min(contact_terms) < 0  # MuJoCo now computes the forces mujoco-py left at zero
    else:
        assert set(contact_terms) == {0.0}


@pytest.mark.parametrize("env_id", [DIR, VEL, ANT])
def test_an_action_beyond_the_range_costs_what_mujoco_applies_the_range_edge(env_id):
    """MuJoCo clamps controls to their range, so an action of 1e200 moves the body as the edge
    does; it now costs as the edge does too (before: a reward of -inf)."""
    results = []
    for scale in (1e200, 1.0):
        env = gym.make(env_id)
        task = env.unwrapped.sample_tasks(1, np.random.default_rng(0))[0]
        env.reset(seed=3, options={"task": task})
        sign = np.where(np.arange(env.action_space.shape[0]) % 2, -1.0, 1.0)
        obs, reward, *_ = env.step(scale * sign)
        results.append((obs, reward))
    (obs_big, big), (obs_edge, edge) = results
    assert np.isfinite(big) and big == edge and np.array_equal(obs_big, obs_edge)


@pytest.mark.parametrize("env_id, dim", [(DIR, 20), (VEL, 20), (ANT, 27)])
def test_observation_dims(env_id, dim):
    env = gym.make(env_id)
    obs, _ = env.reset(seed=0)
    assert obs.shape == env.observation_space.shape == (dim,)
    obs, *_ = env.step(env.action_space.sample())
    assert obs.shape == (dim,)


@pytest.mark.parametrize("env_id", [DIR, VEL])
def test_cheetah_observation_is_qpos_without_x_qvel_and_the_current_torso_position(env_id):
    env = gym.make(env_id)
    env.reset(seed=0)
    data = env.unwrapped.data
    for _ in range(5):
        obs, *_ = env.step(env.action_space.sample())
        np.testing.assert_array_equal(obs[:8], data.qpos[1:])
        np.testing.assert_array_equal(obs[8:17], data.qvel)
        # The torso's origin now: x = rootx, z = 0.7 (its height in the model) + rootz.
        np.testing.assert_allclose(obs[17:], [data.qpos[0], 0.0, 0.7 + data.qpos[1]], atol=1e-12)


def test_ant_observation_is_qpos_without_xy_and_qvel():
    env = gym.make(ANT)
    env.reset(seed=0)
    obs, *_ = env.step(env.action_space.sample())
    data = env.unwrapped.data
    np.testing.assert_array_equal(obs, np.concatenate([data.qpos[2:], data.qvel]))


@pytest.mark.parametrize("env_id", [DIR, VEL, ANT])
def test_episodes_are_truncated_at_200_steps_never_terminated(env_id):
    env = gym.make(env_id)
    env.reset(seed=0)
    zero = np.zeros(env.action_space.shape, dtype=np.float32)  # the Ant stands: stays healthy
    for t in range(1, 201):
        action = zero if env_id == ANT else env.action_space.sample()
        *_, terminated, truncated, _ = env.step(action)
        assert not terminated
        assert truncated == (t == 200)


@pytest.mark.parametrize("z", [1.3, 3.0])
def test_ant_terminates_when_the_torso_leaves_0_2_to_1(z):
    """Lifted above 1.0 (a torso put below 0.2 is pushed out of the floor within the step)."""
    env = gym.make(ANT)
    env.reset(seed=0)
    u = env.unwrapped
    qpos = u.data.qpos.copy()
    qpos[2] = z
    u.set_state(qpos, np.zeros(u.model.nv))
    *_, terminated, truncated, info = env.step(np.zeros(8, dtype=np.float32))
    assert u.data.qpos[2] > 1.0
    assert terminated and not truncated
    assert info["reward_healthy"] == 0.0


def test_ant_pays_no_healthy_reward_on_the_step_that_ends_an_unhealthy_episode():
    """Gymnasium's Ant-v5 rule (PEARL paid the 1 on that step too): from the same state, the
    step that terminates pays what Ant-v5's survive term pays, 0, and the reward is the other
    terms alone; on the healthy step before it both pay 1."""
    ours, v5 = gym.make(ANT, contact_cost_weight=5e-4), gym.make("Ant-v5")
    for env in (ours, v5):
        env.reset(seed=0)
    qpos = ours.unwrapped.data.qpos.copy()
    zero = np.zeros(8, dtype=np.float32)
    results = []
    for env in (ours, v5):
        steps = []
        for z in (qpos[2], 1.3):  # standing: healthy; lifted above 1.0: terminates
            state = qpos.copy()
            state[2] = z
            env.unwrapped.set_state(state, np.zeros(env.unwrapped.model.nv))
            steps.append(env.step(zero))
        results.append(steps)
    (healthy, ending), (v5_healthy, v5_ending) = results
    assert not healthy[2] and not v5_healthy[2]
    assert healthy[4]["reward_healthy"] == v5_healthy[4]["reward_survive"] == 1.0
    assert ending[2] and v5_ending[2]  # terminated: the torso is above 1.0
    assert ending[4]["reward_healthy"] == v5_ending[4]["reward_survive"] == 0.0
    parts = ("reward_forward", "reward_ctrl", "reward_contact")
    assert ending[1] == sum(ending[4][k] for k in parts)


def _make_step_and_blow_up(env_ids, import_package):
    """Script: make and step each env, then one step from a huge velocity, which makes MuJoCo warn
    ("Nan, Inf or huge value in QVEL"); its default handler appends that to ./MUJOCO_LOG.TXT."""
    return (f"import {'kshot_paper, ' if import_package else ''}gymnasium as gym\n"
            f"for env_id in {env_ids!r}:\n"
            "    env = gym.make(env_id); env.reset(seed=0)\n"
            "    for _ in range(5): env.step(env.action_space.sample())\n"
            "    env.unwrapped.data.qvel[0] = 1e12\n"
            "    env.step(env.action_space.sample())\n"
            "    env.close()\n")


def test_no_mujoco_log_file_after_making_and_stepping_the_envs(tmp_path):
    ours, bare = tmp_path / "ours", tmp_path / "bare"
    ours.mkdir()
    bare.mkdir()
    out = subprocess.run([sys.executable, "-c", _make_step_and_blow_up([DIR, VEL, ANT], True)],
                         cwd=ours, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert "MuJoCo: Nan, Inf or huge value" in out.stderr  # warned, through Python's warnings
    assert not (ours / "MUJOCO_LOG.TXT").exists()
    # The control: the same with gymnasium's bare env and MuJoCo's default handler leaves the file.
    out = subprocess.run([sys.executable, "-c", _make_step_and_blow_up(["Ant-v5"], False)],
                         cwd=bare, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert (bare / "MUJOCO_LOG.TXT").exists()
