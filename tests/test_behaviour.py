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
    early, late = behaviour.EARLY_STEPS, 10
    one = np.ones(early + late)
    slow_start = np.r_[np.zeros(early), np.full(late, 3.0)]  # mean +1, nothing early
    # task +1: trials go +, −; test + at 2.  task −1 (Ant's θ = π): trials −, −; test + at 0.5.
    v = [[slow_start, -one, 2 * one], [-one, -one, 0.5 * one]]
    for tasks in ([{"direction": 1}, {"direction": -1}], [{"angle": 0.0}, {"angle": np.pi}]):
        m = behaviour.measures("cheetah_dir", _evaluation(tasks, v))
        assert m == pytest.approx({"trial_sign": 0.75, "test_sign": 0.5,
                                   "trial1_early": (0 + 1) / 2, "test_early": (2 - 0.5) / 2})


def test_ants_measures_count_the_episodes_that_ran_the_whole_horizon():
    one, ended = np.ones(10), np.r_[np.ones(4), np.full(6, np.nan)]  # fell after 4 steps
    v = [[one, ended, one], [ended, ended, ended]]
    tasks = [{"angle": 0.0}, {"angle": np.pi}]
    m = behaviour.measures("ant_dir", _evaluation(tasks, v))
    assert m["trial_full"] == pytest.approx(0.25) and m["test_full"] == pytest.approx(0.5)
    assert m["test_sign"] == pytest.approx(0.5)  # an ended episode's mean is over its steps
    assert "trial_full" not in behaviour.measures("cheetah_dir", _evaluation(tasks, v))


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


def _direction_record(method, adaptation, seed, test_signs, steps="96000"):
    """A cheetah_dir record whose final evaluation's two trials go + and − on every task and
    whose test episodes go the task's way on the tasks ``test_signs`` marks 1."""
    import pandas as pd

    from kshot_paper.records import Record

    tasks = [{"direction": 1 if i % 2 == 0 else -1} for i in range(len(test_signs))]
    one = np.ones(6)
    v = [[one, -one, one * t["direction"] * (1 if ok else -1)]
         for t, ok in zip(tasks, test_signs, strict=True)]
    config = {"benchmark": "cheetah_dir", "method": method, "adaptation": adaptation,
              "seed": seed, "preset": "quick", "inner_lr": 0.1, "trials": 2, "horizon": 6}
    return Record(Path(f"{method}{adaptation}{seed}"), config, {}, "COMPLETED",
                  pd.DataFrame(columns=["name", "step", "value"]), None,
                  {steps: _evaluation(tasks, v)})


def test_the_measures_table_takes_one_value_per_seed_then_a_t_interval_over_seeds():
    from scipy import stats

    from kshot_paper.records import Record

    recs = [_direction_record("kshot", "reparam", s, ok) for s, ok in
            ((1, [1, 1, 1, 1]), (2, [1, 1, 0, 0]), (3, [1, 1, 1, 0]))]
    recs += [_direction_record("kshot", "none", 1, [0, 1, 0, 1]),
             Record(Path("no-behaviour"), {"method": "oracle", "adaptation": "none"}, {},
                    "COMPLETED", None, None)]
    table = behaviour.measures_table(recs, "cheetah_dir").set_index("method")
    assert list(table.index) == ["K-shot (reparam, eq. 17)", "context only (no adaptation)"]
    method = table.loc["K-shot (reparam, eq. 17)"]
    assert method["n"] == 3 and method["trial_sign"] == 0.5  # one of two trials, every seed
    values = np.array([1.0, 0.5, 0.75])  # each seed's test_sign
    half = stats.t.ppf(0.975, 2) * values.std(ddof=1) / np.sqrt(3)
    assert method["test_sign"] == pytest.approx(0.75)
    assert method["test_sign_low"] == pytest.approx(0.75 - half)
    assert method["test_sign_high"] == 1.0  # 0.75 + half is past 1: a fraction's interval stops
    assert method["test_sign_seeds"] == {1: 1.0, 2: 0.5, 3: 0.75}
    one = table.loc["context only (no adaptation)"]
    assert one["n"] == 1 and np.isnan(one["test_sign_low"])  # no interval from one seed
    text = behaviour.measures_markdown(table.reset_index())
    assert "| K-shot (reparam, eq. 17) | 3 | 0.50 [0.50, 0.50] | 0.75 [" in text
    assert "| context only (no adaptation) | 1 | 0.50 | 0.50 |" in text
    with pytest.raises(ValueError, match="kept no evaluation at 50000 env steps"):
        behaviour.measures_table(recs, "cheetah_dir", steps="50000")
    with pytest.raises(ValueError, match="benchmark='nav2d'"):
        behaviour.measures_table(recs, "nav2d")


def test_a_mujoco_benchmarks_figures_include_its_behaviour_from_the_lowest_seed(tmp_path):
    import matplotlib

    matplotlib.use("Agg")
    from kshot_paper import plots

    recs = [_direction_record("kshot", "reparam", s, [1, 1]) for s in (2, 1)]
    recs += [_direction_record("kshot", "none", 1, [1, 0]),
             _direction_record("kshot", "score", 1, [1, 1])]  # not a row of the figure
    rows = plots.behaviour_rows(recs)
    assert list(rows) == ["K-shot (eq. 17), seed 1", "context only, seed 1"]
    assert rows["K-shot (eq. 17), seed 1"] is recs[1]
    for rec in recs:  # draw_figures reads the learning curves too
        rec.metrics = pd_metrics()
    names = {p.name for p in plots.draw_figures("cheetah_dir", recs, tmp_path)}
    assert {"fig4_cheetah_dir.png", "behaviour_cheetah_dir.png"} <= names
    for rec in recs:
        rec.behaviour = None
    names = {p.name for p in plots.draw_figures("cheetah_dir", recs, tmp_path / "none")}
    assert "behaviour_cheetah_dir.png" not in names and "fig4_cheetah_dir.png" in names


def pd_metrics():
    import pandas as pd

    return pd.DataFrame({"name": ["test/return"] * 3, "step": [1000, 2000, 3000],
                         "value": [1.0, 2.0, 3.0]})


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


def test_a_runs_behaviour_over_training_draws_a_row_per_kept_evaluation_in_order():
    import matplotlib

    matplotlib.use("Agg")
    import pandas as pd

    from kshot_paper import plots
    from kshot_paper.records import Record

    tasks = [{"direction": 1}, {"direction": -1}]
    kept = {str(k): {"tasks": tasks, "x_velocity": behaviour.encode(np.full((2, 3, 8), k / 1e5))}
            for k in (500_000, 100_000, 300_000)}  # as a dict may hold them: not in order
    rec = Record(Path("a"), {"benchmark": "cheetah_dir"}, {}, "COMPLETED",
                 pd.DataFrame(columns=["name", "step", "value"]), None, kept)
    rows = plots.behaviour_over_training(rec, "K-shot, seed 1")
    assert list(rows) == ["K-shot, seed 1, 100 k", "K-shot, seed 1, 300 k", "K-shot, seed 1, 500 k"]
    fig = plots.behaviour_figure(rows, "cheetah_dir")
    axes = fig.get_axes()
    assert [a.get_title() for a in axes[::2]] == [f"{r}: direction +" for r in rows]
    # each row draws its own evaluation: the test episode's velocity is its env steps / 100 k
    assert [a.get_lines()[-1].get_ydata()[0] for a in axes[::2]] == pytest.approx([1, 3, 5])
    long = plots.behaviour_over_training(rec, "K-shot (eq. 17), β = 0.1 (off preset), seed 1")
    titles = [a.get_title() for a in plots.behaviour_figure(long, "cheetah_dir").get_axes()]
    assert titles[0] == "K-shot (eq. 17), β = 0.1 (off preset), seed 1, 100 k\ndirection +"
    with pytest.raises(ValueError, match="kept no evaluation at 200000 env steps"):
        plots.behaviour_figure({"x": (rec, "200000")}, "cheetah_dir")
    with pytest.raises(ValueError, match="keeps no behaviour.json"):
        plots.behaviour_over_training(Record(Path("b"), {}, {}, "COMPLETED", None, None), "x")


def test_the_long_behaviour_figure_takes_the_methods_lowest_seed_at_its_preset_beta_first(
        tmp_path, monkeypatch):
    import matplotlib

    matplotlib.use("Agg")
    import pandas as pd

    from kshot_paper import plots
    from kshot_paper.config import preset_inner_lr
    from kshot_paper.records import Record

    own = preset_inner_lr("cheetah_dir", "long", "reparam")
    ev = {"100000": {"tasks": [{"direction": 1}],
                     "x_velocity": behaviour.encode(np.ones((1, 3, 4)))}}

    def rec(seed, beta, method="kshot", adaptation="reparam"):
        config = {"benchmark": "cheetah_dir", "preset": "long", "method": method,
                  "adaptation": adaptation, "inner_lr": beta, "seed": seed}
        return Record(Path(f"{method}{seed}{beta}"), config, {}, "COMPLETED",
                      pd.DataFrame(columns=["name", "step", "value"]), None, ev)

    drawn, draw = [], plots.behaviour_figure
    monkeypatch.setattr(plots, "behaviour_figure",
                        lambda rows, *a, **k: drawn.append(list(rows)) or draw(rows, *a, **k))
    off = [rec(3, 0.1), rec(1, 0.1)]
    paths = plots.training_behaviour_figures({"cheetah_dir": off}, tmp_path)
    assert [p.name for p in paths] == ["behaviour_cheetah_dir_long.png",
                                       "behaviour_cheetah_dir_long.pdf"]
    assert drawn.pop() == ["K-shot (eq. 17), β = 0.1 (off preset), seed 1, 100 k"]
    plots.training_behaviour_figures({"cheetah_dir": [*off, rec(2, own)]}, tmp_path)
    assert drawn.pop() == ["K-shot (eq. 17), seed 2, 100 k"]  # the preset's β first
    assert plots.training_behaviour_figures(
        {"cheetah_dir": [rec(1, own, "oracle", "none")]}, tmp_path) == []  # no method record


def test_the_ants_behaviour_figure_marks_each_episode_that_ended_early(tmp_path):
    import matplotlib

    matplotlib.use("Agg")
    import pandas as pd

    from kshot_paper import plots
    from kshot_paper.records import Record

    v = np.ones((2, 3, 20))
    v[0, 1, 7:] = np.nan  # task 1's trial 2 fell at step 7; every other episode ran 20 steps
    tasks = [{"angle": 0.0}, {"angle": np.pi}]
    ev = {"50000": {"tasks": tasks, "x_velocity": behaviour.encode(v)}}
    rec = Record(Path("a"), {"benchmark": "ant_dir"}, {}, "COMPLETED",
                 pd.DataFrame(columns=["name", "step", "value"]), None, ev)
    fig = plots.behaviour_figure({"K-shot": rec}, "ant_dir")
    marks = [(ax.get_title(), line.get_xdata()[0]) for ax in fig.get_axes()
             for line in ax.get_lines() if line.get_marker() == "x"]
    assert marks == [("K-shot: direction +", 6)]  # its last step, in the panel of its task
    legend = [t.get_text() for t in fig.legends[0].get_texts()]
    assert "episode ended early" in legend and legend.count("trial 1") == 1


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


def test_the_table_command_prints_each_methods_measures_and_refuses_a_folder_without_any(
        tmp_path, capsys):
    folder = Path(__file__).resolve().parents[1] / "records" / "probes" / "learner" / "ant_dir"
    assert behaviour.main(["--table", str(folder)]) == 0
    out = capsys.readouterr().out
    assert out.startswith("| method | n (seeds) | trial_sign (95 % t interval) |")
    assert "| oracle (true task) | 2 |" in out
    for argv, said in ((["--table", str(tmp_path)], "no COMPLETED record with behaviour.json"),
                       (["--table", str(tmp_path / "absent")], "is not a folder"),
                       (["--table", str(folder), "run"], "takes no RUN_DIR"),
                       ([], "give RUN_DIR and RECORD_DIR")):
        with pytest.raises(SystemExit) as exit_:
            behaviour.main(argv)
        assert exit_.value.code == 2 and said in capsys.readouterr().err


@pytest.mark.parametrize("benchmark", behaviour.BENCHMARKS)
def test_the_docs_measures_tables_are_the_ones_the_quick_records_give(benchmark):
    from kshot_paper.records import load_records

    root = Path(__file__).resolve().parents[1]
    recs = [r for r in load_records(root / "records" / "quick" / benchmark) if r.behaviour]
    if not recs:
        pytest.skip(f"no quick {benchmark} record keeps behaviour.json")
    table = behaviour.measures_markdown(behaviour.measures_table(recs, benchmark))
    mark = f"<!-- behaviour:quick/{benchmark} -->\n"
    assert mark + table + "\n" in (root / "docs" / "results.md").read_text(), (
        f"docs/results.md's measures of {benchmark} differ from the records: paste the output "
        f"of `python -m kshot_paper.behaviour --table records/quick/{benchmark}` after {mark}")
