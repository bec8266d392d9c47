"""The learner check's reference: the task in the observation, evaluations as the trainer's."""

import numpy as np
import pytest

from kshot_paper.envs.tasks import make_env, meta_split
from kshot_paper.learner_check import TaskInObservation, check_reference_config, evaluate, ex


def _wrapped(benchmark="cheetah_dir", split=0):
    return TaskInObservation(make_env(benchmark, disable_env_checker=True),
                             meta_split(benchmark)[split])


def test_the_observation_ends_with_the_features_of_the_task_that_sets_the_reward():
    env = _wrapped()
    assert env.observation_space.shape == (20 + env.unwrapped.task_feature_dim,)
    seen = set()
    env.action_space.seed(0)
    obs, _ = env.reset(seed=3)
    for _ in range(40):
        task = env.unwrapped.task
        np.testing.assert_array_equal(obs[20:], env.unwrapped.task_features(task))
        a = env.action_space.sample()
        _, r, _, _, info = env.step(a)
        # cheetah_dir's reward is d·v_x − 0.05‖a‖²: the appended d is the one rewarded
        assert r == pytest.approx(task["direction"] * info["x_velocity"]
                                  - 0.05 * float(np.sum(np.square(a))), rel=1e-5, abs=1e-5)
        seen.add(task["direction"])
        obs, _ = env.reset()
    assert seen == {-1, 1}  # both training tasks are drawn


def test_a_given_task_is_kept_and_a_seed_repeats_the_draws():
    env = _wrapped()
    obs, _ = env.reset(seed=1, options={"task": {"direction": -1}})
    assert env.unwrapped.task == {"direction": -1} and obs[-1] == -1
    draws = []
    for _ in range(2):
        env.reset(seed=11)
        draws.append([env.reset()[0][-1] for _ in range(12)])
    assert draws[0] == draws[1]


def test_evaluation_cycles_over_the_test_tasks_deterministically():
    env = _wrapped(split=1)
    still = np.zeros(env.action_space.shape)
    # standing still earns 0 on both directions but the reset noise: the mean is tiny
    value = evaluate(lambda obs: still, env, meta_split("cheetah_dir")[1], 4,
                     np.random.default_rng(0))
    assert abs(value) < 5
    again = evaluate(lambda obs: still, env, meta_split("cheetah_dir")[1], 4,
                     np.random.default_rng(0))
    assert value == again
    tasks_seen = []
    evaluate(lambda obs: (tasks_seen.append(obs[-1]), still)[1], env,
             meta_split("cheetah_dir")[1], 4, np.random.default_rng(0))
    # 200 steps per episode, tasks in the meta-test order, cycling
    assert [tasks_seen[i * 200] for i in range(4)] == [-1, 1, -1, 1]


@pytest.mark.parametrize("key,value", [("benchmark", "nav2d"), ("algo", "td3"),
                                       ("env_steps", 0), ("seed", -1), ("eval_every", True)])
def test_a_bad_reference_config_is_refused_naming_key_and_value(key, value):
    cfg = {"benchmark": "cheetah_dir", "algo": "sac", "seed": 1, "env_steps": 10,
           "eval_every": 5, "n_eval_tasks": 2, "torch_threads": 1, key: value}
    with pytest.raises(ValueError, match=f"{key}={value!r}"):
        check_reference_config(cfg)


def test_a_short_reference_run_logs_test_returns_against_env_steps():
    r = ex.run(config_updates={"env_steps": 240, "eval_every": 120, "n_eval_tasks": 2},
               options={"--loglevel": "ERROR", "--capture": "sys"})
    assert r.status == "COMPLETED"
    assert r.info["env_steps"] == 240 and r.info["final_eval"]["test/return"] == r.result
    assert r.info["library"].startswith("stable-baselines3 ")
    assert type(r.info["torch"]) is str  # not torch's TorchVersion, which JSON spells out


def test_pearl_mean_is_the_mean_of_its_five_seeds_interpolated():
    from kshot_paper.learner_check import pearl_mean

    value, n = pearl_mean("cheetah_dir", 100_000)
    assert n == 5 and value == pytest.approx(565, abs=1)  # the anchors' README: 565 ± 26
    assert pearl_mean("ant_dir", 100_000)[0] == pytest.approx(184, abs=1)


def test_a_rung_is_named_by_what_it_changes_from_the_long_preset(tmp_path):
    from types import SimpleNamespace

    from kshot_paper.config import resolved_config
    from kshot_paper.learner_check import rung_key, rung_label

    base = resolved_config(["cheetah_dir", "long", "oracle"])
    same = SimpleNamespace(config={**base, "seed": 7, "max_env_steps": 100_000})
    assert rung_key(same, base) == () and rung_label(()).startswith("long preset")
    probe = SimpleNamespace(config={**base, "batch_transitions": 256, "critic_updates": 1200,
                                    "hidden": [300, 300, 300]})
    key = rung_key(probe, base)
    assert key == (("batch_transitions", 256), ("critic_updates", 1200),
                   ("hidden", (300, 300, 300)))
    assert rung_label(key) == ("256 independent transitions, 1200 critic steps/it, "
                               "hidden 300×300×300")
    ref = SimpleNamespace(config={"algo": "sac", "benchmark": "cheetah_dir"})
    assert rung_label(rung_key(ref, base)) == "stable-baselines3 SAC (defaults)"
    # a run of the strong preset and the same config given as --set on long are one rung
    strong = SimpleNamespace(config=resolved_config(["cheetah_dir", "strong", "oracle"]))
    given = SimpleNamespace(config={**base, "batch_transitions": 256, "critic_updates": 1200,
                                    "replay_meta_updates": 100, "encoder_every": 12})
    assert rung_key(strong, base) == rung_key(given, base)
    assert rung_label(rung_key(strong, base)).startswith("strong preset (")
    # K-shot takes a step: its step size is part of the rung, the strong preset's is 0.01
    kbase = resolved_config(["cheetah_dir", "long"])
    at = {b: SimpleNamespace(config={**given.config, "method": "kshot",
                                     "adaptation": "reparam", "inner_lr": b})
          for b in (0.01, 0.03)}
    assert rung_key(at[0.01], kbase) == rung_key(
        SimpleNamespace(config=resolved_config(["cheetah_dir", "strong"])), kbase)
    assert rung_label(rung_key(at[0.01], kbase), steps=True).startswith("strong preset (")
    assert rung_label(rung_key(at[0.03], kbase), steps=True) == \
        "strong preset, step size β = 0.03"
    # context only and the oracle take none: their β is not part of what they learn
    nbase = resolved_config(["cheetah_dir", "long"], {"adaptation": "none"})
    for beta in (0.01, 0.03):
        none = SimpleNamespace(config={**at[beta].config, "adaptation": "none"})
        assert rung_key(none, nbase) == rung_key(given, base)


def test_the_docs_command_rewrites_only_the_marked_tables(tmp_path, monkeypatch):
    from kshot_paper import learner_check

    monkeypatch.setattr(learner_check, "ladder_markdown",
                        lambda bench, method, **kw: f"| {method} table |")
    doc = tmp_path / "learner.md"
    doc.write_text("intro\n<!-- ladder:kshot -->\n| stale |\n<!-- /ladder:kshot -->\nend\n")
    assert learner_check.update_docs(doc) == ["kshot"]
    assert doc.read_text() == ("intro\n<!-- ladder:kshot -->\n| kshot table |\n"
                               "<!-- /ladder:kshot -->\nend\n")
    assert learner_check.update_docs(doc) == []
    doc.write_text("<!-- ladder:ant_dir/oracle -->\nold\n<!-- /ladder:ant_dir/oracle -->\n")
    monkeypatch.setattr(learner_check, "ladder_markdown",
                        lambda bench, method, **kw: f"| {bench} {method} |")
    assert learner_check.update_docs(doc) == ["ant_dir/oracle"]
    assert "| ant_dir oracle |" in doc.read_text()


@pytest.mark.parametrize("benchmark", ["cheetah_dir", "ant_dir"])
@pytest.mark.parametrize("method", ["oracle", "kshot", "none"])
def test_the_docs_hold_the_ladder_tables_the_records_give(method, benchmark):
    """docs/learner.md shows `python -m kshot_paper.learner_check table` as the committed
    records give it: commit a probe's record with the table it changes."""
    from pathlib import Path

    from kshot_paper.learner_check import ladder_markdown

    root = Path(__file__).resolve().parents[1]
    table = ladder_markdown(benchmark, method=method,
                            probes=root / "records" / "probes" / "learner",
                            long_records=root / "records" / "long")
    assert table in (root / "docs" / "learner.md").read_text()


def test_a_resumed_runs_cost_counts_only_the_env_steps_its_process_made():
    from types import SimpleNamespace

    from kshot_paper.learner_check import _per_100k

    cfg = {"n_tasks": 2, "trials": 2, "horizon": 200}
    whole = SimpleNamespace(config=cfg, info={"cpu_minutes": 9.0, "env_steps": 100_800})
    resumed = SimpleNamespace(config=cfg, info={"cpu_minutes": 9.0, "env_steps": 100_800,
                                                "resumed_from": {"iteration": 10}})
    assert _per_100k(whole) == (pytest.approx(9.0 * 1e5 / 100_800), "cpu")
    assert _per_100k(resumed) == (pytest.approx(9.0 * 1e5 / 88_800), "cpu")


def test_the_behaviour_figure_has_a_row_per_strong_learner_and_says_when_none(tmp_path):
    """A row for every strong-preset K-shot and oracle record that kept behaviour.json (each
    row's label names its evaluation's env steps when they differ), and a clear error for a
    folder with none."""
    import json

    from PIL import Image

    from kshot_paper import learner_check as lc

    paths = lc.behaviour_figure(figures_dir=tmp_path)
    assert paths[0].name == "learner_check_behaviour_cheetah_dir.png"
    with Image.open(paths[0]) as im:
        assert im.size[1] > im.size[0]  # one row per learner and seed: taller than wide
    strong = [p for p in (lc.PROBES / "cheetah_dir").iterdir()
              if (p / "behaviour.json").exists()
              and json.loads((p / "config.json").read_text()).get("encoder_every") == 12]
    assert len(strong) >= 4
    with pytest.raises(ValueError, match="no strong-preset record with behaviour.json"):
        lc.behaviour_figure(probes=tmp_path / "empty", figures_dir=tmp_path)


def test_the_ladder_counts_gradient_steps_per_env_step_that_the_run_made():
    """On Ant, episodes that end early make iterations shorter than n_tasks · (K + 1) · H: an
    iteration's env steps are the run's env steps over its iterations (one loss/q each)."""
    import pandas as pd

    from kshot_paper.learner_check import _env_steps_per_iteration

    class Rec:
        config = {"n_tasks": 2, "trials": 2, "horizon": 200}
        info = {"env_steps": 7000}
        metrics = pd.DataFrame({"name": ["loss/q"] * 10, "step": range(10), "value": 0.0})

        def metric(self, name):
            return self.metrics[self.metrics.name == name][["step", "value"]]

    assert _env_steps_per_iteration(Rec()) == 700
    Rec.metrics = Rec.metrics.iloc[:0]
    assert _env_steps_per_iteration(Rec()) == 1200  # no iterations logged: the nominal count


def test_the_ladder_figure_draws_the_strong_rung_with_its_critics_form_changed_only():
    from kshot_paper.learner_check import _strong_and_critic_form, strong_key

    strong = strong_key()
    assert _strong_and_critic_form(strong, "cheetah_dir")
    droq = tuple(sorted({*strong, ("critic_dropout", 0.01), ("critic_layer_norm", True)}))
    assert _strong_and_critic_form(droq, "cheetah_dir")
    wider = tuple(sorted({*strong, ("hidden", (300, 300, 300))}))
    assert not _strong_and_critic_form(wider, "cheetah_dir")
    assert not _strong_and_critic_form((("critic_layer_norm", True),), "cheetah_dir")
