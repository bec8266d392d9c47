"""Sacred experiment and named configs of the K-shot trainer (kept apart from the main).

Named configs: one per benchmark (``nav2d``, ``cheetah_dir``, ``cheetah_vel``, ``ant_dir``), one
per preset (``smoke``: seconds, for tests and CI; ``quick``: a laptop CPU, must show learning;
``paper``: the paper's budgets), and the references (``oracle``, ``random``). The benchmark and
preset pick a row of :data:`PRESETS`; every preset also applies the benchmark's :data:`TUNED`
extras. Without a preset the config is Algorithm 1 as printed: every option beyond the paper
is off. Any key can still be overridden on the command line (``with nav2d quick
n_iterations=50``). Sacred evaluates named configs before this default scope, which is what lets
the defaults below depend on them.

No observer is attached here: ``python -m kshot_paper.train`` attaches the file observer into
``runs/``; tests and notebooks call ``ex.run`` and write nothing by surprise.
"""

from __future__ import annotations

from sacred import Experiment

from kshot_paper.envs.tasks import BENCHMARKS
from kshot_paper.rules import ADAPTATIONS, PRESET_NAMES, ConfigError, check_keys_and_seed


class KShotExperiment(Experiment):
    """Sacred's Experiment, except where sacred itself would refuse a config (a key that is not
    in it, a seed that is not an integer) with its own error: that gets the project's
    :class:`ConfigError`, and the main command a FAILED record, as any other bad value does."""

    def _create_run(self, command_name=None, config_updates=None, named_configs=(), info=None,
                    meta_info=None, options=None):
        updates, refused, first = dict(config_updates or {}), {}, None
        while True:
            try:
                run = super()._create_run(command_name, updates, named_configs, info,
                                          meta_info, options)
                break
            except ConfigError as err:
                if ((command_name or self.default_command) != self.default_command
                        or err.key not in updates):
                    raise
                first = first or err
                refused[err.key] = updates.pop(err.key)
        if first is not None:  # a run without the refused entries, failing before any work
            run.refused_config_error = first
            run.info["refused_config"] = refused
            run.meta_info["config_updates"] = dict(config_updates)
        return run


ex = KShotExperiment("kshot", save_git_info=False)


@ex.config_hook
def _refuse_unknown_keys_and_bad_seeds(config, command_name, logger):
    check_keys_and_seed(config)
    check_preset(config.get("benchmark"), config.get("preset"))
    return {}


def check_preset(benchmark, preset) -> None:
    """Refuse a preset the benchmark does not have (``long`` on nav2d would otherwise train at
    the default sizes), naming the benchmark's presets. Other bad values are left to
    :func:`~kshot_paper.trainer.validate_config`."""
    if preset is None or benchmark not in PRESETS or not isinstance(preset, str):
        return
    if preset in PRESET_NAMES and preset not in PRESETS[benchmark]:
        raise ConfigError(f"preset={preset!r} is not allowed with benchmark={benchmark!r}; "
                          f"its presets are {list(PRESETS[benchmark])}, or None", "preset")


@ex.pre_run_hook
def _fail_a_refused_config(_run):
    if getattr(_run, "refused_config_error", None) is not None:
        raise _run.refused_config_error

# Per benchmark and preset: the sizes that change between presets. Everything else is in the
# default scope below. Measured run times are in the README.
_NAV_NET = {"hidden": (64, 64), "context_dim": 32, "embed_dim": 32}
_MJ_NET = {"hidden": (256, 256), "context_dim": 64, "embed_dim": 64}
# The long preset's sizes (also the base of the strong one).
_LONG = {"n_iterations": 100_000, "max_env_steps": 500_000, "n_tasks": 2,
         "critic_updates": 100, "batch_sequences": 2, "replay_meta_updates": 25,
         "eval_every": 10, "n_eval_tasks": 6, "checkpoint_every": 10, **_MJ_NET,
         **{  # tuned for this budget by short probes (docs/long_preset.md)
             # more learning per critic update at no extra cost
             "policy_lr": 1e-3, "critic_lr": 1e-3, "encoder_lr": 1e-3,
             # against the late collapse of the quick config run on past 400 k
             "twin_q": True, "target_encoder": True,
             # each adaptation's own best step size at the quick budget (2 seeds per
             # value, docs/tuning.md); above ~5e-4 eq. (12)'s step turns its
             # meta-gradient around as soon as Q grows, and θ never learns
             "inner_lr": 0.03, "score_inner_lr": 3e-4}}
PRESETS: dict[str, dict[str, dict]] = {
    "nav2d": {
        "smoke": {"n_iterations": 3, "n_tasks": 4, "critic_updates": 2, "batch_sequences": 4,
                  "replay_meta_updates": 1,
                  "eval_every": 2, "n_eval_tasks": 4, "checkpoint_every": 1,
                  "hidden": (32, 32), "context_dim": 16, "embed_dim": 16, "horizon": 20},
        "quick": {"n_iterations": 500, "n_tasks": 8, "critic_updates": 8, "batch_sequences": 8,
                  "eval_every": 25, "n_eval_tasks": 16, "checkpoint_every": 25, **_NAV_NET},
        "paper": {"n_iterations": 2000, "n_tasks": 20, "critic_updates": 20,
                  "batch_sequences": 16, "eval_every": 50, "n_eval_tasks": 20,
                  "checkpoint_every": 50, **_NAV_NET},
    },
}
for _mj in ("cheetah_dir", "cheetah_vel", "ant_dir"):
    PRESETS[_mj] = {
        "smoke": {"n_iterations": 2, "n_tasks": 2, "critic_updates": 1, "batch_sequences": 2,
                  "replay_meta_updates": 1,
                  "eval_every": 2, "n_eval_tasks": 2, "checkpoint_every": 1,
                  "hidden": (32, 32), "context_dim": 16, "embed_dim": 16, "horizon": 20},
        # Few tasks and many small critic updates (1 per 12 env steps): with 6 tasks and 1 per
        # 120 even the oracle did not learn within the budget (docs/tuning.md).
        "quick": {"n_iterations": 80, "n_tasks": 2, "critic_updates": 100, "batch_sequences": 2,
                  "replay_meta_updates": 25, "eval_every": 10, "n_eval_tasks": 6,
                  "checkpoint_every": 10, **_MJ_NET},
        "paper": {"n_iterations": 2000, "n_tasks": 20, "critic_updates": 100,
                  "batch_sequences": 16, "eval_every": 50, "n_eval_tasks": 20,
                  "checkpoint_every": 50, **_MJ_NET},
        # Fig. 4 at a budget that learns: 500 k env steps for every method (``max_env_steps``
        # ends the run; Ant's early terminations make its iterations shorter, so the iteration
        # count is only a cap). Sizes as quick: an iteration is 1,200 env steps on HalfCheetah.
        "long": dict(_LONG),
        # long's budget and sizes on a learner that keeps pace with PEARL (docs/learner.md):
        # each critic step on 256 independent transitions, one per env step on HalfCheetah
        # (Ant's shorter iterations get more per env step), one θ step per 12 critic steps, and
        # one LSTM encoding of the drawn sequences shared by 12 critic steps; and eq. (17)'s
        # step at β = 0.01, where a θ trained on this schedule gains (long's 0.03 costs it
        # over 100 by 200 k env steps: docs/learner.md)
        "strong": {**_LONG, "batch_transitions": 256, "critic_updates": 1200,
                   "replay_meta_updates": 100, "encoder_every": 12, "inner_lr": 0.01},
    }

# What every preset adds to Algorithm 1 as printed, on every benchmark (measured effects in the
# README's beyond-the-paper table).
_EXTRAS = {
    "explore_weight": 1.0,  # J^SAC(θ) on the trial states also trains the exploring policy
    "bootstrap_across_episodes": True,  # a task's episodes form one MDP for the critic
    "max_grad_norm": 10.0,  # clip every update's gradient norm
    "encoder_forget_bias": 1.0,  # start the LSTM's forget gate open
}

# Values tuned per benchmark, applied by every preset; a key given on the command line still
# wins. One reason per key; the probe runs behind each choice are in docs/tuning.md.
TUNED: dict[str, dict] = {
    **{benchmark: dict(_EXTRAS) for benchmark in ("cheetah_dir", "cheetah_vel", "ant_dir")},
    "nav2d": {
        **_EXTRAS,
        # The progress reward (at most 0.28 a step) is below α·entropy: unscaled, the policy
        # stays near random.
        "reward_scale": 10.0,
        # Lower α collapsed every trial onto one quadrant; 0.2 lets every seed search all four.
        "alpha_temp": 0.2,
        # One meta-update per iteration (Algorithm 1 as printed) leaves θ nearly untrained in
        # the quick budget; one off-policy meta-update per critic update learns within it.
        "replay_meta_updates": 8,
        "policy_lr": 1e-3, "critic_lr": 1e-3, "encoder_lr": 1e-3,  # learn within the budget
        # With one Q the evaluations swung and collapsed as the critic overestimated J^K-shot.
        "twin_q": True,
        # Bootstrap contexts from a slowly following encoder stop the critic's blow-ups;
        # finite_horizon and sequence_clock are left off (no better, search less systematic).
        "target_encoder": True,
    },
}

def preset_inner_lr(benchmark: str, preset: str | None, adaptation: str) -> float:
    """The adaptation step size a preset gives ``adaptation`` (0.1, the paper's, unless the
    preset sets ``inner_lr``, or the adaptation's own key, ``score_inner_lr`` for eq. (12))."""
    p = PRESETS.get(benchmark, {}).get(preset, {}) if preset is not None else {}
    lr = p.get("inner_lr", 0.1)
    key = getattr(ADAPTATIONS.get(adaptation), "step_size_key", None)
    return p.get(key, lr) if key else lr


def resolved_config(named_configs: list[str], updates: dict | None = None) -> dict:
    """The config sacred resolves for ``named_configs`` and ``updates`` (its ``print_config``
    command, output discarded: nothing trains)."""
    import contextlib
    import io

    with contextlib.redirect_stdout(io.StringIO()):
        run = ex.run("print_config", named_configs=list(named_configs),
                     config_updates={"progress": False, **(updates or {})},
                     options={"--loglevel": "ERROR"})
    return dict(run.config)


# The paper's K (trials per task); its H is each benchmark's horizon.
PAPER_TRIALS = {"nav2d": 3, "cheetah_dir": 2, "cheetah_vel": 2, "ant_dir": 2}


@ex.config
def default_config():
    benchmark = "nav2d"  # nav2d | cheetah_dir | cheetah_vel | ant_dir
    preset = None  # None: Algorithm 1 as printed | smoke | quick | long | strong | paper
    seed = 1  # seeds python, numpy, torch and every environment reset
    method = "kshot"  # kshot (the paper) | oracle (true task as context) | random (uniform)
    adaptation = "reparam"  # reparam: eq. (17) | score: eq. (12) | none: no gradient step
    outer_estimator = "critic"  # critic: soft value of θ' on test states | reinforce: eq. (4)
    first_order = False  # drop the second-order term of ∇_θ θ' (keep θ' but cut its graph)
    _p = {} if preset is None else {  # (not a key) a preset's sizes and the TUNED extras
        **TUNED.get(benchmark, {}), **PRESETS.get(benchmark, {}).get(preset, {})}
    trials = PAPER_TRIALS.get(benchmark, 2)  # K: trial episodes per task before adapting
    _h = BENCHMARKS[benchmark].horizon if benchmark in BENCHMARKS else 1  # (not a key)
    horizon = _p.get("horizon", _h)  # H: steps per episode (the benchmark's horizon)
    n_tasks = _p.get("n_tasks", 8)  # N: meta-training tasks per iteration
    n_iterations = _p.get("n_iterations", 100)  # iterations of Algorithm 1's outer loop
    max_env_steps = _p.get("max_env_steps")  # None, or end the run once this many env steps
    inner_lr = preset_inner_lr(benchmark, preset, adaptation)  # α of eqs. (5)/(17): step size
    alpha_temp = _p.get("alpha_temp", 0.2)  # α of eqs. (6)-(10): temperature (start if tuned)
    target_entropy = None  # None: α fixed (the paper); a number: tune α to this entropy/dim
    reward_scale = _p.get("reward_scale", 1.0)  # rewards are scaled by this in L^Q
    gamma = 0.99  # discount of eq. (9)
    policy_lr = _p.get("policy_lr", 3e-4)  # β for θ (Adam)
    critic_lr = _p.get("critic_lr", 3e-4)  # β for ψ, η (Adam)
    encoder_lr = _p.get("encoder_lr", 3e-4)  # β for φ (Adam)
    delta = 0.005  # δ: soft update rate of the target V̂ (Algorithm 1, line 16)
    critic_updates = _p.get("critic_updates", 8)  # L^Q/L^V steps per iteration
    batch_sequences = _p.get("batch_sequences", 8)  # task sequences per critic batch
    batch_transitions = _p.get("batch_transitions", 0)  # 0: every slot of them | n: n drawn
    encoder_every = _p.get("encoder_every", 1)  # (n drawn) re-encode every k-th critic step
    replay_meta_updates = _p.get("replay_meta_updates", 0)  # extra θ steps from D (0: Alg. 1)
    replay_capacity = 2000  # task sequences kept in D
    explore_weight = _p.get("explore_weight", 0.0)  # weight of J^SAC(θ) on the trial states
    bootstrap_across_episodes = _p.get("bootstrap_across_episodes", False)  # episodes: one MDP
    finite_horizon = _p.get("finite_horizon", False)  # the horizon's last step is terminal
    sequence_clock = _p.get("sequence_clock", False)  # observe the fraction of the sequence left
    target_encoder = _p.get("target_encoder", False)  # V̂'s bootstrap contexts from a slow φ copy
    twin_q = _p.get("twin_q", False)  # two critics, their minimum as Q (SAC's clipped double Q)
    max_grad_norm = _p.get("max_grad_norm", 0.0)  # gradient-norm clip for every update (0: none)
    hidden = _p.get("hidden", (256, 256))  # hidden widths of π, Q and V
    critic_layer_norm = _p.get("critic_layer_norm", False)  # LayerNorm in Q's and V's layers
    critic_dropout = _p.get("critic_dropout", 0.0)  # dropout rate in Q's and V's layers (DroQ)
    context_dim = _p.get("context_dim", 32)  # LSTM size = context size
    embed_dim = _p.get("embed_dim", 32)  # transition embedding size
    encoder_forget_bias = _p.get("encoder_forget_bias", 0.0)  # initial LSTM forget-gate bias
    eval_every = _p.get("eval_every", 10)  # evaluate on the meta-test tasks every E iterations
    n_eval_tasks = _p.get("n_eval_tasks", 8)  # meta-test tasks per evaluation
    eval_deterministic = True  # test phase of evaluations acts with the mean action
    checkpoint_every = _p.get("checkpoint_every", 10)  # atomic checkpoint every M iterations
    checkpoint_dir = None  # None: the file observer's run directory (no checkpoints without one)
    resume = None  # a run directory (or checkpoint file) to continue from
    env_kwargs = {}  # passed to gymnasium.make, e.g. {"close_loophole": True} for nav2d
    device = "cpu"  # cpu | cuda | auto (cuda if there is one): networks and updates run there
    torch_threads = 1  # intra-op threads (1: two runs in parallel fill a 2-core machine)
    progress = True  # show a tqdm progress bar
    del _p, _h


@ex.named_config
def nav2d():
    benchmark = "nav2d"  # the sparse 2D navigation task (ProMP's corner goals)


@ex.named_config
def cheetah_dir():
    benchmark = "cheetah_dir"  # HalfCheetahForwardBack


@ex.named_config
def cheetah_vel():
    benchmark = "cheetah_vel"  # HalfCheetahRandVel


@ex.named_config
def ant_dir():
    benchmark = "ant_dir"  # AntRandDir


@ex.named_config
def smoke():
    preset = "smoke"  # seconds: for tests and CI


@ex.named_config
def quick():
    preset = "quick"  # minutes on one core: shows learning


@ex.named_config
def long():
    preset = "long"  # MuJoCo only: 500 k env steps per run (about 1-2 h on one core)


@ex.named_config
def strong():
    preset = "strong"  # MuJoCo only: long's 500 k env steps, 12x its updates (about 3 h a run)


@ex.named_config
def paper():
    preset = "paper"  # the paper's budgets (see the README for the compute estimate)


@ex.named_config
def oracle():
    method = "oracle"  # SAC with the true task parameter as its context (upper reference)
    adaptation = "none"


@ex.named_config
def random():
    method = "random"  # uniform random actions (lower reference)
    adaptation = "none"
