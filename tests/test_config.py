"""The config: the default is Algorithm 1 as printed and the presets add the tuned extras; one
rule per key, kept in step with the sacred config; every bad value, unknown key or seed gets one
ConfigError naming the key, the value and what is allowed, and a run refused for it is recorded
FAILED."""

import json
import math

import pytest
import snapshot
from sacred.observers import FileStorageObserver
from snapshot import BENCHMARKS, resolved_config

import kshot_paper.train  # noqa: F401  (registers the experiment's main function)
from kshot_paper.config import PRESETS, TUNED, ex
from kshot_paper.config import resolved_config as resolve
from kshot_paper.trainer import CONFIG_RULES, PRESET_NAMES, ConfigError, validate_config

#: Every option beyond the paper at its "off" value: the paper's algorithm.
PAPER = {
    "method": "kshot", "adaptation": "reparam", "outer_estimator": "critic",
    "first_order": False,  # the second-order meta-gradient through eq. (17)'s step
    "replay_meta_updates": 0,  # one meta-update per iteration (Algorithm 1, line 12)
    "explore_weight": 0.0,  # θ is trained by ∇_θ J^{K-shot} alone
    "bootstrap_across_episodes": False,  # eq. (9) on each episode's own transitions
    "max_grad_norm": 0.0, "encoder_forget_bias": 0.0, "reward_scale": 1.0,
    "target_entropy": None,  # a fixed α
    "twin_q": False, "target_encoder": False, "finite_horizon": False, "sequence_clock": False,
}


@pytest.mark.parametrize("named", [[], *([b] for b in BENCHMARKS)], ids=str)
def test_without_a_preset_the_config_is_algorithm_1_as_printed(named):
    cfg = resolved_config(named)
    assert cfg["preset"] is None
    assert {key: cfg[key] for key in PAPER} == PAPER


@pytest.mark.parametrize("bench", BENCHMARKS)
def test_every_preset_applies_the_tuned_extras_under_its_own_sizes(bench):
    """TUNED reaches every preset; a key a preset sets itself wins over TUNED."""
    for preset in PRESETS[bench]:
        cfg = resolved_config([bench, preset])
        want = {k: v for k, v in {**TUNED[bench], **PRESETS[bench].get(preset, {})}.items()
                if k not in PRESET_ONLY}
        assert {k: cfg[k] for k in want} == {k: list(v) if isinstance(v, tuple) else v
                                             for k, v in want.items()}
    assert TUNED[bench]["explore_weight"] > 0 and TUNED[bench]["bootstrap_across_episodes"]


#: preset entries that are not config keys: a preset's value for one method only
PRESET_ONLY = {"score_inner_lr"}


@pytest.mark.parametrize("bench", ["cheetah_dir", "cheetah_vel", "ant_dir"])
def test_the_long_preset_gives_each_adaptation_its_own_step_size(bench):
    long = PRESETS[bench]["long"]
    assert resolved_config([bench, "long"])["inner_lr"] == long["inner_lr"]
    score = ex.run("print_config", named_configs=[bench, "long"],
                   config_updates={"adaptation": "score"}, options={"--loglevel": "ERROR"})
    assert score.config["inner_lr"] == long["score_inner_lr"] != long["inner_lr"]
    quick = ex.run("print_config", named_configs=[bench, "quick"],
                   config_updates={"adaptation": "score"}, options={"--loglevel": "ERROR"})
    assert quick.config["inner_lr"] == resolved_config([bench, "quick"])["inner_lr"] == 0.1
    given = ex.run("print_config", named_configs=[bench, "long"],
                   config_updates={"adaptation": "score", "inner_lr": 0.5},
                   options={"--loglevel": "ERROR"})
    assert given.config["inner_lr"] == 0.5  # the command line still wins
    assert set(PRESET_ONLY).isdisjoint(default_config())


def test_a_preset_the_benchmark_lacks_is_refused_naming_its_presets():
    for preset in ("long", "strong"):
        with pytest.raises(ConfigError, match=rf"preset='{preset}' is not allowed with "
                           r"benchmark='nav2d'; its presets are \['smoke', 'quick', 'paper'\]"):
            resolved_config(["nav2d", preset])
    with pytest.raises(ConfigError, match="preset='long' is not allowed with benchmark='nav2d'"):
        resolve(["nav2d"], {"preset": "long"})


@pytest.mark.parametrize("bench", ["cheetah_dir", "cheetah_vel", "ant_dir"])
def test_the_strong_preset_is_long_with_the_learner_that_keeps_pace(bench):
    """Same budget and sizes as long; the update schedule differs, and eq. (17)'s step size,
    which on that schedule gains at 0.01 and loses at long's 0.03 (docs/learner.md)."""
    long, strong = resolved_config([bench, "long"]), resolved_config([bench, "strong"])
    changed = {k: (long[k], strong[k]) for k in long if long[k] != strong[k]}
    assert changed == {"preset": ("long", "strong"), "batch_transitions": (0, 256),
                       "critic_updates": (100, 1200), "replay_meta_updates": (25, 100),
                       "encoder_every": (1, 12), "inner_lr": (0.03, 0.01)}
    score = [resolve([bench, p], {"adaptation": "score"})["inner_lr"]
             for p in ("long", "strong")]
    assert score[0] == score[1] == PRESETS[bench]["long"]["score_inner_lr"]


def test_algorithm_1_as_printed_runs_and_trains_theta_through_the_meta_update_only():
    """The bare default at tiny sizes: one iteration completes with Algorithm 1's updates only
    (the exploration term is 0, no meta-update from the replay buffer)."""
    small = {"n_iterations": 1, "n_tasks": 2, "critic_updates": 1, "batch_sequences": 2,
             "eval_every": 1, "n_eval_tasks": 2, "hidden": (16,), "context_dim": 8,
             "embed_dim": 8, "horizon": 10, "progress": False}
    capture = snapshot.MetricsCapture()
    ex.observers.append(capture)
    try:
        r = ex.run(config_updates=small, options={"--loglevel": "ERROR"})
    finally:
        ex.observers.remove(capture)
    assert r.status == "COMPLETED" and r.config["explore_weight"] == 0.0
    assert "loss/meta" in capture.metrics and "loss/meta_replay" not in capture.metrics
    assert [value for _, value in capture.metrics["loss/explore"]] == [0.0]


def default_config() -> dict:
    return dict(ex.configurations[0]())


def test_every_config_key_has_a_rule_and_every_rule_a_key():
    keys = set(default_config())
    assert keys - set(CONFIG_RULES) == set(), "give each new config key a rule in CONFIG_RULES"
    assert set(CONFIG_RULES) - keys == set(), "a rule for a key the config does not have"


def test_every_preset_of_the_config_is_an_allowed_choice():
    for bench, presets in PRESETS.items():
        assert set(presets) <= set(PRESET_NAMES), bench
    for name in PRESET_NAMES:
        validate_config({**default_config(), "preset": name})


# Values each kind of rule must refuse; a bool is never a number.
BAD = {
    "int>=1": [0, -1, True, 1.5, "3", None],
    "int>=0": [-1, True, 0.5, "0", None],
    "number>=0": [-1.0, True, False, "0.1", math.nan, math.inf, None],
    "[0,1]": [True, False, -0.1, 1.5, "0.5", math.nan, None],
    "choice": ["bogus", "", None, 1, True],
    "flag": [1, 0, "yes", None],
}
KIND = {
    **dict.fromkeys(("trials", "horizon", "n_tasks", "n_iterations", "critic_updates",
                     "batch_sequences", "replay_capacity", "eval_every", "n_eval_tasks",
                     "checkpoint_every", "context_dim", "embed_dim", "torch_threads",
                     "encoder_every"), "int>=1"),
    **dict.fromkeys(("replay_meta_updates", "batch_transitions"), "int>=0"),
    **dict.fromkeys(("inner_lr", "alpha_temp", "policy_lr", "critic_lr", "encoder_lr",
                     "max_grad_norm", "explore_weight", "reward_scale"), "number>=0"),
    "gamma": "[0,1]", "delta": "[0,1]", "critic_dropout": "[0,1]",
    **dict.fromkeys(("benchmark", "method", "adaptation", "outer_estimator"), "choice"),
    **dict.fromkeys(("first_order", "twin_q", "bootstrap_across_episodes", "finite_horizon",
                     "sequence_clock", "target_encoder", "critic_layer_norm",
                     "eval_deterministic", "progress"),
                    "flag"),
}
OTHER_BAD = {
    "seed": [-1, 2**32, 2**63, True, 1.5, "abc", None],
    "preset": ["bogus", "", 3, True, ["quick"]],  # None is allowed: Algorithm 1 as printed
    "device": ["gpu", "", None, True, 0],
    "max_env_steps": [0, -5, True, 2.5, "100"],
    "target_entropy": [True, "low", math.nan, math.inf],
    "encoder_forget_bias": [True, "1", math.nan, None],
    "hidden": [[], [0, 64], [True, 64], [64.0], "64", None, 64],
    "checkpoint_dir": [3, "", ["runs"]],
    "resume": [3, "", True],
    "env_kwargs": [[], "close_loophole", None],
}
CASES = [(k, v) for k, kind in KIND.items() for v in BAD[kind]]
CASES += [(k, v) for k, values in OTHER_BAD.items() for v in values]


def test_the_cases_cover_every_rule():
    assert {k for k, _ in CASES} == set(CONFIG_RULES)


@pytest.mark.parametrize("key,value", CASES, ids=[f"{k}={v!r}" for k, v in CASES])
def test_a_bad_value_of_any_key_names_key_value_and_what_is_allowed(key, value):
    with pytest.raises(ConfigError) as err:
        validate_config({**default_config(), key: value})
    assert str(err.value) == f"{key}={value!r} is not allowed; {CONFIG_RULES[key].allowed}"
    assert err.value.key == key


@pytest.mark.parametrize("key,value", [("max_env_steps", None), ("max_env_steps", 1),
                                       ("target_entropy", None), ("target_entropy", -1),
                                       ("gamma", 1), ("delta", 0), ("seed", 0),
                                       ("seed", 2**32 - 1), ("hidden", (8,)),
                                       ("checkpoint_dir", "runs/x"), ("encoder_forget_bias", -2)])
def test_good_values_pass(key, value):
    validate_config({**default_config(), key: value})


def test_an_unknown_key_names_the_nearest_key_and_all_of_them():
    with pytest.raises(ConfigError) as err:
        validate_config({**default_config(), "critc_lr": 1e-3})
    msg = str(err.value)
    assert msg.startswith("critc_lr=0.001 is not allowed: 'critc_lr' is not a config key; "
                          "did you mean 'critic_lr'?")
    assert str(sorted(CONFIG_RULES)) in msg


def _observed_run(tmp_path, **updates):
    obs = FileStorageObserver(str(tmp_path))
    ex.observers.append(obs)
    try:
        with pytest.raises(ConfigError) as err:
            ex.run(named_configs=["nav2d", "smoke"], config_updates={"progress": False,
                                                                     **updates},
                   options={"--loglevel": "ERROR"})
    finally:
        ex.observers.remove(obs)
    run_dir = next(tmp_path.glob("[0-9]*"))
    return err.value, json.loads((run_dir / "run.json").read_text()), run_dir


@pytest.mark.parametrize("updates,key", [
    ({"seed": "abc"}, "seed"), ({"seed": True}, "seed"), ({"seed": -3}, "seed"),
    ({"critc_lr": 1.0}, "critc_lr"), ({"bogus": 1, "seed": "x"}, "bogus"),
    ({"preset": "bogus"}, "preset"), ({"gamma": True}, "gamma"), ({"delta": True}, "delta"),
])
def test_a_refused_config_is_the_projects_error_and_a_failed_record(tmp_path, updates, key):
    """Sacred would refuse an unknown key or a non-integer seed with its own errors before any
    record exists; here they fail as any other bad value does."""
    err, record, run_dir = _observed_run(tmp_path, **updates)
    assert err.key == key and f"{key}={updates[key]!r} is not allowed" in str(err)
    assert record["status"] == "FAILED"
    assert str(err) in "".join(record["fail_trace"])
    assert record["meta"]["config_updates"] == {"progress": False, **updates}
    assert not (run_dir / "checkpoint.pt").exists()


def test_the_command_line_prints_the_projects_error_for_a_bad_seed(tmp_path, capsys):
    with pytest.raises(SystemExit) as stop:
        ex.run_commandline(["train", "-l", "ERROR", "-F", str(tmp_path), "with", "nav2d",
                            "smoke", "progress=False", "seed=abc"])
    assert stop.value.code == 1
    err = capsys.readouterr().err
    assert "ConfigError: seed='abc' is not allowed; it must be an integer in [0, 2**32 - 1]" in err
    assert "AssertionError" not in err
    record = json.loads(next(tmp_path.glob("[0-9]*/run.json")).read_text())
    assert record["status"] == "FAILED"


def test_the_largest_allowed_seed_trains_and_the_next_is_refused_before_any_work():
    """sacred seeds numpy's global generator, whose limit is 2**32 - 1: the rule says so
    instead of numpy's own ValueError from inside sacred."""
    done = ex.run(named_configs=["nav2d", "smoke"], config_updates={
        "seed": 2**32 - 1, "progress": False, "n_iterations": 1}, options={"--loglevel": "ERROR"})
    assert done.status == "COMPLETED"
    with pytest.raises(ConfigError, match=r"seed=4294967296 is not allowed; it must be an "
                                          r"integer in \[0, 2\*\*32 - 1\]"):
        ex.run(named_configs=["nav2d", "smoke"], config_updates={"seed": 2**32,
                                                                  "progress": False},
               options={"--loglevel": "ERROR"})


def test_env_kwargs_reach_the_environment_and_a_key_it_lacks_is_refused_naming_its_keys():
    """The documented example trains (sacred used to refuse the added key with its own
    ConfigAddedError); a key the environment does not take is refused before any work."""
    done = ex.run(named_configs=["nav2d", "smoke"], config_updates={
        "env_kwargs": {"close_loophole": True}, "progress": False, "n_iterations": 1},
        options={"--loglevel": "ERROR"})
    assert done.status == "COMPLETED" and done.config["env_kwargs"] == {"close_loophole": True}
    with pytest.raises(ConfigError, match=r"env_kwargs=\{'bogus': 1\} is not allowed; nav2d's "
                                          r"environment takes \['close_loophole', 'task'\]"):
        validate_config({**default_config(), "env_kwargs": {"bogus": 1}})
    with pytest.raises(ConfigError, match="the episode length is the config's horizon"):
        validate_config({**default_config(), "env_kwargs": {"horizon": 5}})


@pytest.mark.parametrize("key,value", [("n_tasks", 10**9), ("replay_capacity", 10**9),
                                       ("horizon", 10**9), ("hidden", (10**9,))])
def test_sizes_that_cannot_fit_are_refused_before_anything_is_allocated(key, value):
    """Before: a raw MemoryError, or a climb past 1 GB that went on (n_tasks = 10**9)."""
    import resource

    from kshot_paper.trainer import KShotTrainer

    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    cfg = {**resolve(["cheetah_dir", "smoke"]), key: value}
    pattern = (r"^these sizes do not fit: they need about [0-9.e+]+ GiB, [0-9.e+]+ GiB of it "
               r"for ([^(]*) \(.*\), and this machine has [0-9.]+ GiB available$")
    with pytest.raises(ConfigError, match=pattern) as err:
        KShotTrainer(cfg)
    part = str(err.value).split(" GiB of it for ")[1].split(" (the")[0]
    assert key in part  # the part that needs the most is named by the key that sized it
    grown = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before  # kB
    assert grown < 200_000


def test_reading_a_config_or_a_record_does_not_load_the_trainer_or_torch():
    import subprocess
    import sys

    code = ("import sys, kshot_paper.config, kshot_paper.records, kshot_paper.rules; "
            "print(sorted({'torch', 'kshot_paper.trainer'} & set(sys.modules)))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, timeout=120)
    assert out.stdout.strip() == "[]"
