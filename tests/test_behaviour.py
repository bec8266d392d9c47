"""The per-step measures of the trials and test episodes, checked against the simulator."""

import json
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import kshot_paper  # noqa: F401  (registers the environments)
from kshot_paper import behaviour
from kshot_paper.envs.tasks import BENCHMARKS


def rollout(benchmark, steps=40, seed=0):
    """Observations of one random episode, with the simulator's values after each step."""
    env = gym.make(BENCHMARKS[benchmark].env_id)
    rng = np.random.default_rng(seed)
    task = env.unwrapped.sample_tasks(1, rng)[0]
    obs, _ = env.reset(seed=seed, options={"task": task})
    env.action_space.seed(seed)
    observations, sim = [obs], []
    for _ in range(steps):
        obs, _, terminated, _, info = env.step(env.action_space.sample())
        data = env.unwrapped.data
        sim.append({"info": info, "qpos": data.qpos.copy(), "qvel": data.qvel.copy()})
        observations.append(obs)
        if terminated:
            break
    return np.array(observations), sim


@pytest.mark.parametrize("benchmark", ["cheetah_dir", "cheetah_vel"])
def test_the_cheetahs_velocity_is_the_one_its_reward_pays(benchmark):
    obs, sim = rollout(benchmark)
    v = behaviour.episode_measures(benchmark, obs)["x_velocity"]
    assert len(v) == len(sim)
    np.testing.assert_allclose(v, [s["info"]["x_velocity"] for s in sim], rtol=1e-5,
                               atol=1e-4)


def test_the_ants_velocity_height_and_heading_are_the_simulators():
    obs, sim = rollout("ant_dir", steps=60)
    m = behaviour.episode_measures("ant_dir", obs)
    np.testing.assert_allclose(m["x_velocity"], [s["qvel"][0] for s in sim], atol=1e-6)
    np.testing.assert_allclose(m["torso_height"], [s["qpos"][2] for s in sim], atol=1e-6)
    # the yaw of the torso's quaternion: rotating the body's x axis gives the heading
    for s, yaw in zip(sim, m["heading"], strict=True):
        w, x, y, z = s["qpos"][3:7] / np.linalg.norm(s["qpos"][3:7])
        x_axis = np.array([1 - 2 * (y * y + z * z), 2 * (x * y + w * z)])
        assert yaw == pytest.approx(np.arctan2(x_axis[1], x_axis[0]), abs=1e-5)


def test_nav2d_has_no_measures_and_says_for_which_benchmarks_they_are():
    with pytest.raises(ValueError, match="benchmark='nav2d' has no behaviour measures"):
        behaviour.episode_measures("nav2d", np.zeros((3, 3)))


def test_an_encoded_array_round_trips_at_float16_and_an_evaluation_is_a_few_kb():
    a = np.random.default_rng(0).normal(0, 3, size=(6, 3, 200))
    a[0, 2, 150:] = np.nan  # an episode that ended early
    blob = behaviour.encode(a)
    back = behaviour.decode(json.loads(json.dumps(blob)))
    assert back.shape == (6, 3, 200) and np.isnan(back[0, 2, 150:]).all()
    np.testing.assert_allclose(back[~np.isnan(back)], a[~np.isnan(a)], rtol=1e-3, atol=1e-3)
    assert len(json.dumps(blob)) < 10_000  # one measure of a long-preset evaluation
    with pytest.raises(ValueError, match="dtype float16"):
        behaviour.decode({**blob, "dtype": "float64"})


def test_the_final_evaluation_and_the_first_past_each_milestone_are_kept():
    kept = {}
    for steps, final in ((96_000, False), (108_000, False), (120_000, False),
                         (300_000, False), (312_000, False), (500_400, True)):
        if behaviour.due(steps, kept, final):
            kept[str(steps)] = {}
    assert list(kept) == ["108000", "300000", "500400"]
    assert behaviour.due(1_000, {}, True) and not behaviour.due(1_000, {}, False)


def test_an_evaluation_keeps_every_task_and_episode_with_nan_after_an_early_end():
    obs, _ = rollout("cheetah_dir", steps=20)
    short = {"obs": obs[:11].tolist()}
    whole = {"obs": obs.tolist()}
    trajs = [{"task": {"direction": 1}, "trials": [whole, short], "test": whole},
             {"task": {"direction": -1}, "trials": [short, whole], "test": short}]
    m = behaviour.evaluation_measures("cheetah_dir", trajs, horizon=20)
    v = behaviour.decode(m["x_velocity"])
    assert m["tasks"] == [{"direction": 1}, {"direction": -1}] and v.shape == (2, 3, 20)
    assert np.isnan(v[0, 1, 10:]).all() and not np.isnan(v[0, 1, :10]).any()
    assert not np.isnan(v[0, 0]).any() and np.isnan(v[1, 2, 10:]).all()


def test_a_mujoco_run_records_its_final_evaluations_measures_and_publishing_keeps_them(
        tmp_path):
    from sacred.observers import FileStorageObserver

    from kshot_paper import records
    from kshot_paper.train import ex

    obs = FileStorageObserver(str(tmp_path / "runs"))
    ex.observers.append(obs)
    try:
        run = ex.run(named_configs=["ant_dir", "smoke"], config_updates={"progress": False},
                     options={"--loglevel": "ERROR"})
    finally:
        ex.observers.remove(obs)
    rec = records.load_record(obs.dir)
    cfg = run.config
    (steps,) = rec.behaviour  # smoke: the final evaluation only (no milestone reached)
    assert int(steps) == rec.info["env_steps"]
    shape = [cfg["n_eval_tasks"], cfg["trials"] + 1, cfg["horizon"]]
    for name in ("x_velocity", "torso_height", "heading"):
        assert behaviour.decode(rec.behaviour[steps][name]).shape == tuple(shape)
    # the test episode's measures are those of the final evaluation's trajectories
    test_obs = np.array(rec.trajectories[0]["test"]["obs"])
    height = behaviour.decode(rec.behaviour[steps]["torso_height"])[0, -1]
    n = len(test_obs) - 1
    np.testing.assert_allclose(height[:n], test_obs[1:, 0], rtol=2e-3)
    pub = records.load_record(records.publish(rec.path, tmp_path / "pub", trajectories=False))
    assert pub.trajectories is None and pub.behaviour == rec.behaviour



def _evaluation(tasks, velocities):
    return {"tasks": tasks, "x_velocity": behaviour.encode(np.asarray(velocities, float))}


def test_direction_measures_count_the_trials_and_tests_that_go_the_tasks_way():
    steps = np.ones(10)
    # task +1: trials go +, −; test +.  task −1 (Ant's θ = π): trials −, −; test +.
    v = [[steps, -steps, steps], [-steps, -steps, steps]]
    for tasks in ([{"direction": 1}, {"direction": -1}], [{"angle": 0.0}, {"angle": np.pi}]):
        m = behaviour.measures("cheetah_dir", _evaluation(tasks, v))
        assert m == {"trial_sign": 0.75, "test_sign": 0.5}


def test_velocity_measures_correlate_the_trials_with_the_target_and_score_the_test():
    targets = [0.5, 1.5, 2.5]
    trial = [np.full(8, t * 2) for t in targets]  # trials follow v* (correlation 1)
    test = [np.full(8, t + 0.25) for t in targets]  # the test misses by 0.25 a step
    v = [[tr, tr, te] for tr, te in zip(trial, test, strict=True)]
    m = behaviour.measures("cheetah_vel", _evaluation([{"velocity": t} for t in targets], v))
    assert m["trial_corr"] == pytest.approx(1.0) and m["test_error"] == pytest.approx(0.25)
    flat = [[np.ones(8), np.ones(8), te] for te in test]  # trials that ignore the task
    m = behaviour.measures("cheetah_vel", _evaluation([{"velocity": t} for t in targets], flat))
    assert np.isnan(m["trial_corr"])


@pytest.mark.parametrize("benchmark", ["cheetah_dir", "cheetah_vel"])
def test_the_behaviour_figure_draws_a_row_per_method_and_a_panel_per_task(benchmark, tmp_path):
    from pathlib import Path

    import matplotlib

    matplotlib.use("Agg")
    import pandas as pd

    from kshot_paper import plots
    from kshot_paper.records import Record

    tasks = ([{"direction": 1}, {"direction": -1}, {"direction": 1}] if benchmark ==
             "cheetah_dir" else [{"velocity": v} for v in (2.5, 0.3, 1.2, 1.9, 0.8)])
    v = np.random.default_rng(0).normal(size=(len(tasks), 3, 20))
    ev = {"120000": {"tasks": tasks, "x_velocity": behaviour.encode(v)}}

    def rec(name):
        return Record(Path(name), {"benchmark": benchmark}, {}, "COMPLETED",
                      pd.DataFrame(columns=["name", "step", "value"]), None, ev)

    fig = plots.behaviour_figure({"K-shot": rec("a"), "context only": rec("b")}, benchmark)
    axes = fig.get_axes()
    n = 2 if benchmark == "cheetah_dir" else 4  # distinct directions; 4 velocities of 5
    assert len(axes) == 2 * n
    titles = [a.get_title() for a in axes]
    assert titles[0].startswith("K-shot") and titles[n].startswith("context only")
    if benchmark == "cheetah_vel":
        assert [t.split("= ")[1] for t in titles[:n]] == ["0.30", "0.80", "1.90", "2.50"]
    assert len(axes[0].get_lines()) >= 3  # two trials and the test
    assert plots.save(fig, "behaviour", tmp_path)[0].stat().st_size > 10_000
    with pytest.raises(ValueError, match="no record with behaviour measures"):
        plots.behaviour_figure({"x": Record(Path("c"), {}, {}, "COMPLETED",
                                            pd.DataFrame(), None)}, benchmark)


def _smoke_run(tmp_path, bench="cheetah_dir", **updates):
    from sacred.observers import FileStorageObserver

    from kshot_paper import records
    from kshot_paper.train import ex

    obs = FileStorageObserver(str(tmp_path / "runs"))
    ex.observers.append(obs)
    try:
        ex.run(named_configs=[bench, "smoke"], config_updates={"progress": False, **updates},
               options={"--loglevel": "ERROR"})
    finally:
        ex.observers.remove(obs)
    return Path(obs.dir), records.publish(obs.dir, tmp_path / "pub", trajectories=False)


def test_a_checkpoint_evaluated_again_gives_velocities_its_rewards_agree_with(tmp_path):
    """HalfCheetahForwardBack pays d·v − 0.05‖a‖² a step, so a test episode's return is at
    most Σ d·v over its steps; the re-evaluation joins the record's own final one without
    replacing it."""
    run_dir, pub = _smoke_run(tmp_path)
    own = json.loads((pub / behaviour.ARTIFACT).read_text())
    steps, ev = behaviour.reevaluate(run_dir, pub, n_eval_tasks=3)
    v = behaviour.decode(ev["x_velocity"])
    assert v.shape == (3, 3, 20)  # tasks × (K = 2 trials + the test) × the smoke horizon
    sign = np.array([behaviour._direction(t) for t in ev["tasks"]])
    bound = float(np.mean((sign[:, None] * v[:, -1]).sum(axis=1)))
    assert ev["reevaluated"]["test/return"] <= bound + 0.05  # float16 velocities
    assert ev["reevaluated"]["code"].keys() >= {"commit", "uncommitted_changes"}
    with pytest.raises(ValueError, match="the run's own evaluation"):
        behaviour.add_to_record(pub, steps, ev)
    behaviour.add_to_record(pub, steps + "-again", ev)  # another key: kept beside
    kept = json.loads((pub / behaviour.ARTIFACT).read_text())
    assert kept[steps] == own[steps] and kept[steps + "-again"]["reevaluated"]


def test_a_record_of_another_config_is_refused_before_evaluating(tmp_path):
    from kshot_paper.checkpoint import CheckpointError

    run_dir, pub = _smoke_run(tmp_path)
    cfg = json.loads((pub / "config.json").read_text())
    (pub / "config.json").write_text(json.dumps({**cfg, "seed": cfg["seed"] + 1}))
    with pytest.raises(CheckpointError, match="seed"):
        behaviour.reevaluate(run_dir, pub)
    from kshot_paper.checkpoint import load_trainer

    with pytest.raises(ValueError, match="may change only"):
        load_trainer(run_dir, hidden=[8])
