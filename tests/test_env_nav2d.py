"""Navigation2D: ProMP's sparse corner reward, its max score, its loophole, the flag closing it."""

import math

import gymnasium as gym
import numpy as np
import pytest

import kshot_paper  # noqa: F401  (registers the environments)
from kshot_paper.envs import nav2d
from kshot_paper.envs.nav2d import (
    CORNERS,
    closed_corner_reward,
    corner_reward,
    entry_distance,
    loophole_actions,
    loophole_return,
    loophole_upper_bound,
    max_score,
)

ENV_ID = "kshot_paper/Navigation2D-v0"
DIAG = 0.2 * math.sqrt(2.0)  # the longest step
ORIGIN = np.zeros(2)
NE = np.array([2.0, 2.0])


def run(env, goal, actions, seed=0):
    """Reset to ``goal`` and play ``actions``: (start, rewards, infos)."""
    _, info = env.reset(seed=seed, options={"task": {"goal": list(goal)}})
    rewards, infos = [], []
    for a in actions:
        _, r, terminated, truncated, step_info = env.step(np.asarray(a, dtype=np.float64))
        rewards.append(r)
        infos.append(step_info)
    return info["position"], np.array(rewards), infos


def greedy_rollout(env, goal, seed):
    obs, info = env.reset(seed=seed, options={"task": {"goal": list(goal)}})
    total, truncated = 0.0, False
    while not truncated:
        obs, r, _, truncated, _ = env.step(np.clip(np.asarray(goal) - obs[:2], -0.2, 0.2))
        total += r
    return info["position"], total


def axis_detour_actions(start, goal, out_steps, horizon=100):
    """Out along +x just below the axis (zero-reward quadrant IV), then greedily to g = (2, 2)."""
    first = [[0.2, -0.2], [0.2, -0.2]]  # y ≤ −0.2: in quadrant IV whatever the start
    out = np.array(first + [[0.2, 0.0]] * (out_steps - 2))
    turn = nav2d.rollout_positions(start, out)[-1]
    return np.vstack([out, nav2d.greedy_actions(turn, goal, horizon - out_steps)])


# -- the reward formula: hand-computed cases ---------------------------------------------------


def test_reward_pays_progress_only_on_entering_or_moving_within_the_goal_quadrant():
    # Zero area: progress inside ‖s'‖₁ < 0.5 pays nothing.
    assert corner_reward(np.array([0.1, 0.1]), np.array([0.2, 0.2]), NE) == 0.0
    # Leaving the zero area into the goal's quadrant pays the progress from s (itself unpaid).
    assert corner_reward(np.array([0.2, 0.2]), np.array([0.4, 0.4]), NE) == pytest.approx(DIAG)
    # Wrong quadrant: no reward for the NE goal, progress for the SE goal.
    s, s2 = np.array([1.0, -0.5]), np.array([1.2, -0.5])
    assert corner_reward(s, s2, NE) == 0.0
    se = np.array([2.0, -2.0])
    assert corner_reward(s, s2, se) == pytest.approx(np.hypot(1, 1.5) - np.hypot(0.8, 1.5))
    # Moving away inside the goal's quadrant is penalized.
    assert corner_reward(np.array([1.0, 1.0]), np.array([0.8, 0.8]), NE) == pytest.approx(-DIAG)
    # On an axis two corners are nearest: the point is in both quadrants.
    on_axis = np.array([1.0, 0.0])
    assert nav2d.in_goal_quadrant(on_axis, NE) and nav2d.in_goal_quadrant(on_axis, se)
    assert not nav2d.in_goal_quadrant(on_axis, np.array([-2.0, 2.0]))
    # Batched.
    out = corner_reward(np.zeros((5, 3, 2)), np.full((5, 3, 2), 0.4), NE)
    assert out.shape == (5, 3) and np.allclose(out, np.hypot(2, 2) - np.hypot(1.6, 1.6))


def test_env_reward_equals_the_formula_over_random_rollouts():
    env = gym.make(ENV_ID)
    rng = np.random.default_rng(0)
    corners = np.array(CORNERS)
    seen = {"zero_area": 0, "other_quadrant": 0, "paid": 0}
    for episode, task in enumerate(env.unwrapped.sample_tasks(12, rng)):
        goal = np.array(task["goal"])
        drift = 0.08 * (episode % 3) * np.array([math.cos(episode), math.sin(episode)])
        _, info = env.reset(seed=episode, options={"task": task})
        s = info["position"]
        for _ in range(100):
            a = (drift + rng.uniform(-0.35, 0.35, size=2)).astype(np.float32)
            _, r, _, _, info = env.step(a)
            s2 = s + np.clip(a.astype(np.float64), -0.2, 0.2)
            np.testing.assert_allclose(info["position"], s2, rtol=0, atol=1e-12)
            nearest = corners[np.argmin(np.linalg.norm(corners - s2, axis=1))]
            zero_area = abs(s2[0]) + abs(s2[1]) < 0.5
            if zero_area:
                expected, case = 0.0, "zero_area"
            elif not np.array_equal(nearest, goal):
                expected, case = 0.0, "other_quadrant"
            else:
                expected = np.linalg.norm(s - goal) - np.linalg.norm(s2 - goal)
                case = "paid"
            seen[case] += 1
            assert r == pytest.approx(expected, abs=1e-12)
            assert info["in_zero_area"] == zero_area
            assert info["in_goal_quadrant"] == np.array_equal(nearest, goal)
            assert info["distance_to_goal"] == pytest.approx(np.linalg.norm(s2 - goal), abs=1e-12)
            s = s2
    assert min(seen.values()) > 25, seen  # every branch of the reward was exercised


def test_actions_are_clipped_per_axis_to_0_2():
    env = gym.make(ENV_ID)
    assert env.action_space == gym.spaces.Box(-0.2, 0.2, (2,), np.float32)
    _, info = env.reset(seed=3)
    start = info["position"]
    _, _, _, _, info = env.unwrapped.step(np.array([5.0, -0.05]))
    np.testing.assert_allclose(info["position"] - start, [0.2, -0.05], atol=1e-12)
    _, _, _, _, info2 = env.unwrapped.step(np.array([-7.0, -9.0]))
    np.testing.assert_allclose(info2["position"] - info["position"], [-0.2, -0.2], atol=1e-12)


def test_observation_is_position_and_remaining_fraction_and_episodes_truncate_at_100():
    env = gym.make(ENV_ID)
    obs, info = env.reset(seed=1)
    assert obs.shape == (3,) and env.observation_space.shape == (3,)
    assert np.all(np.abs(obs[:2]) <= 0.2) and obs[2] == 1.0
    np.testing.assert_array_equal(obs[:2], info["position"])
    for t in range(1, 101):
        obs, _, terminated, truncated, info = env.step(env.action_space.sample())
        np.testing.assert_array_equal(obs[:2], info["position"])
        assert obs[2] == pytest.approx((100 - t) / 100)
        assert not terminated
        assert truncated == (t == 100)


# -- max score -----------------------------------------------------------------------------


@pytest.mark.parametrize("corner", CORNERS)
def test_max_score_from_the_origin_is_1_8_sqrt2(corner):
    assert max_score(ORIGIN, np.array(corner)) == pytest.approx(1.8 * math.sqrt(2.0))
    assert max_score(ORIGIN, np.array(corner)) == pytest.approx(2.5456, abs=1e-4)
    assert entry_distance(ORIGIN, np.array(corner)) == pytest.approx(1.8 * math.sqrt(2.0))


@pytest.mark.parametrize("corner", CORNERS)
def test_max_score_is_the_return_of_a_simulated_greedy_rollout(corner):
    env = gym.make(ENV_ID)
    for seed in range(5):
        start, total = greedy_rollout(env, corner, seed)
        assert total == pytest.approx(max_score(start, np.array(corner)), abs=1e-9)
        assert total == pytest.approx(entry_distance(start, np.array(corner)), abs=1e-9)
        assert 2.2 < total < 2.9


# -- the loophole --------------------------------------------------------------------------


def test_loophole_earns_six_times_the_max_score_within_the_horizon():
    best = loophole_return(ORIGIN, NE)
    assert best == pytest.approx(45 * DIAG + 1.8 * math.sqrt(2.0))  # 45 in-out pairs, then home
    assert best == pytest.approx(15.27, abs=0.01)
    assert best == pytest.approx(6 * max_score(ORIGIN, NE))  # 10.8·√2 = 6 × 1.8·√2
    bound = loophole_upper_bound(ORIGIN, NE)
    assert bound == pytest.approx(0.5 * (100 * DIAG + 2 * math.sqrt(2.0)))  # ≈ 15.56
    assert best <= bound <= best + DIAG + 1e-12  # from the origin: within one step's pay


def test_loophole_returns_are_what_the_env_pays_from_random_starts_and_all_corners():
    env = gym.make(ENV_ID)
    for seed, corner in enumerate(CORNERS):
        goal = np.array(corner)
        _, info = env.reset(seed=seed)
        start = info["position"]
        _, rewards, _ = run(env, corner, loophole_actions(start, goal), seed=seed)
        assert rewards.sum() == pytest.approx(loophole_return(start, goal), abs=1e-9)
        assert rewards.sum() > 5 * max_score(start, goal)
        assert rewards.sum() <= loophole_upper_bound(start, goal)


def test_a_detour_along_an_axis_also_beats_the_max_score():
    env = gym.make(ENV_ID)
    _, info = env.reset(seed=0)
    start = info["position"]
    returns = []
    for out_steps in (20, 40, 55):
        _, rewards, infos = run(env, NE, axis_detour_actions(start, NE, out_steps), seed=0)
        assert not infos[out_steps - 1]["in_goal_quadrant"]  # the detour is through quadrant IV
        returns.append(rewards.sum())
    assert max(returns) > 3 * max_score(start, NE)  # ≈ 9.2 for 55 steps out
    assert max(returns) < loophole_return(start, NE)


def test_random_action_sequences_respect_the_upper_bound():
    rng = np.random.default_rng(1)
    for _ in range(200):
        start = rng.uniform(-0.2, 0.2, size=2)
        goal = np.array(CORNERS[rng.integers(4)])
        actions = rng.uniform(-0.3, 0.3, size=(100, 2)) + 0.1 * np.sign(goal)
        total = nav2d.episode_rewards(start, goal, actions).sum()
        assert total <= loophole_upper_bound(start, goal)


# -- closing the loophole --------------------------------------------------------------------


def test_close_loophole_caps_the_exploits_at_the_max_score():
    env = gym.make(ENV_ID, close_loophole=True)
    _, info = env.reset(seed=0)
    start = info["position"]
    cap = max_score(start, NE)
    _, zigzag, _ = run(env, NE, loophole_actions(start, NE), seed=0)
    assert zigzag.sum() <= cap + 1e-9
    for out_steps in (20, 40, 55):
        _, detour, _ = run(env, NE, axis_detour_actions(start, NE, out_steps), seed=0)
        assert detour.sum() <= cap + 1e-9


@pytest.mark.parametrize("corner", CORNERS)
def test_close_loophole_pays_the_greedy_path_exactly_as_promps_reward(corner):
    faithful, closed = gym.make(ENV_ID), gym.make(ENV_ID, close_loophole=True)
    for seed in range(3):
        _, info = faithful.reset(seed=seed)
        start = info["position"]
        actions = nav2d.greedy_actions(start, np.array(corner))
        _, r_faithful, _ = run(faithful, corner, actions, seed=seed)
        _, r_closed, _ = run(closed, corner, actions, seed=seed)
        np.testing.assert_allclose(r_closed, r_faithful, rtol=0, atol=1e-12)
        assert r_closed.sum() == pytest.approx(max_score(start, np.array(corner)), abs=1e-9)


def test_closed_reward_is_a_potential_difference_and_never_beats_the_entry_distance():
    env = gym.make(ENV_ID, close_loophole=True)
    rng = np.random.default_rng(2)
    for episode in range(20):
        goal = np.array(CORNERS[episode % 4])
        actions = rng.uniform(-0.3, 0.3, size=(100, 2)) + 0.1 * np.sign(goal) * (episode % 3)
        start, rewards, infos = run(env, goal, actions, seed=episode)
        m0 = entry_distance(start, goal)
        positions = np.vstack([start, [i["position"] for i in infos]])
        expected = closed_corner_reward(positions[:-1], positions[1:], goal, m0)
        np.testing.assert_allclose(rewards, expected, rtol=0, atol=1e-12)
        last = infos[-1]
        final = last["distance_to_goal"] if (last["in_goal_quadrant"]
                                             and not last["in_zero_area"]) else m0
        assert rewards.sum() == pytest.approx(m0 - final, abs=1e-9)  # telescopes
        assert rewards.sum() <= m0 + 1e-9
