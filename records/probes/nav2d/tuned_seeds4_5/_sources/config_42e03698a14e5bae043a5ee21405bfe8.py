"""Sacred experiment and named configs of the K-shot trainer (kept apart from the main).

Named configs: one per benchmark (``nav2d``, ``cheetah_dir``, ``cheetah_vel``, ``ant_dir``), one
per preset (``smoke``: seconds, for tests and CI; ``quick``: a laptop CPU, must show learning;
``paper``: the paper's budgets), and the references (``oracle``, ``random``). The benchmark and
preset pick a row of :data:`PRESETS`; any key can still be overridden on the command line
(``with nav2d quick n_iterations=50``). Sacred evaluates named configs before this default
scope, which is what lets the defaults below depend on them.

No observer is attached here: ``python -m kshot_paper.train`` attaches the file observer into
``runs/``; tests and notebooks call ``ex.run`` and write nothing by surprise.
"""

from __future__ import annotations

from sacred import Experiment

from kshot_paper.envs.tasks import BENCHMARKS

ex = Experiment("kshot", save_git_info=False)

# Per benchmark and preset: the sizes that change between presets. Everything else is in the
# default scope below. Measured run times are in the README.
_NAV_NET = {"hidden": (64, 64), "context_dim": 32, "embed_dim": 32}
_MJ_NET = {"hidden": (256, 256), "context_dim": 64, "embed_dim": 64}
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
        # N = 6 tasks and 30 critic updates an iteration (1 update per 120 env steps) left even
        # the oracle at random-level returns after 180 k steps; 2 tasks and 100 updates of 2
        # sequences (1 per 12 steps) let the oracle run within 50 iterations (measured).
        "quick": {"n_iterations": 80, "n_tasks": 2, "critic_updates": 100, "batch_sequences": 2,
                  "replay_meta_updates": 25, "eval_every": 10, "n_eval_tasks": 6,
                  "checkpoint_every": 10, **_MJ_NET},
        "paper": {"n_iterations": 2000, "n_tasks": 20, "critic_updates": 100,
                  "batch_sequences": 16, "eval_every": 50, "n_eval_tasks": 20,
                  "checkpoint_every": 50, **_MJ_NET},
    }

# Values tuned per benchmark (issue 8); a key given on the command line still wins.
TUNED: dict[str, dict] = {
    "nav2d": {
        # The progress reward is at most 0.28 a step, below α·entropy at α = 0.2 for actions in
        # [-0.2, 0.2]²: unscaled, the policy stays near random. ×10 makes reaching the goal
        # worth ~25 against an entropy bonus of ~10 an episode at α = 0.1.
        "reward_scale": 10.0,
        # α = 0.05 or less collapsed every trial onto one quadrant (no data to learn that a
        # failed quadrant should not be tried again). With one critic and no target encoder
        # 0.2 kept the policy near random; with them (below) 0.1 left seed 3 searching only
        # the right half (final 1.16) and 0.2 let all three seeds search all four quadrants
        # (records/probes/nav2d, with the horizon and clock options on: 2.27, 2.48, 2.52
        # against 2.39, 2.28, 1.16 at 0.1).
        # With two critics but without the target encoder below, 0.2 also ends high (2.50,
        # 2.27, 2.28), but Q climbs again and the evaluations drop with it (lowest of the
        # last ten 0.71, 1.22, 1.54 against 1.88, 1.73, 1.87 with it).
        "alpha_temp": 0.2,
        # One meta-update per iteration (Algorithm 1 as printed) left θ nearly untrained in a
        # 10-minute budget; one off-policy meta-update per critic update, and 1e-3 rates, learn
        # the explore-then-exploit behaviour within it.
        "replay_meta_updates": 8,
        "policy_lr": 1e-3, "critic_lr": 1e-3, "encoder_lr": 1e-3,
        # With one Q the method's evaluations swung between 0.2 and 2.4 and collapsed when the
        # critic's estimate of J^K-shot climbed while the returns fell (records/probes/nav2d);
        # two critics and their minimum kept all three seeds rising (final 1.85, 2.05, 0.62
        # against 1.51, 0.44, 0.53 with one Q; mean of the last five evaluations 1.81 vs 0.92).
        "twin_q": True,
        # critic_check (critic/q_* vs critic/return_*) showed each remaining collapse start
        # when Q climbed 15-17 above the soft return the policy earned. Bootstrapping V̂ on
        # contexts from a slowly following encoder stopped every such climb in the runs
        # measured (finals 2.47, 2.43, 2.31 at α = 0.2). finite_horizon and sequence_clock,
        # which fix two other things the check showed, are left off: with them the finals
        # were 2.27, 2.48, 2.52 and the search less systematic (0.85 of the tasks vs 0.98).
        "target_encoder": True,
    },
}

# The paper's K (trials per task); its H is each benchmark's horizon.
PAPER_TRIALS = {"nav2d": 3, "cheetah_dir": 2, "cheetah_vel": 2, "ant_dir": 2}


@ex.config
def default_config():
    benchmark = "nav2d"  # nav2d | cheetah_dir | cheetah_vel | ant_dir
    preset = "quick"  # smoke (seconds) | quick (a laptop CPU) | paper (the paper's budgets)
    seed = 1  # seeds python, numpy, torch and every environment reset
    method = "kshot"  # kshot (the paper) | oracle (true task as context) | random (uniform)
    adaptation = "reparam"  # reparam: eq. (17) | score: eq. (12) | none: no gradient step
    outer_estimator = "critic"  # critic: soft value of θ' on test states | reinforce: eq. (4)
    first_order = False  # drop the second-order term of ∇_θ θ' (keep θ' but cut its graph)
    _p = {**TUNED.get(benchmark, {}), **PRESETS.get(benchmark, {}).get(preset, {})}  # (no key)
    trials = PAPER_TRIALS.get(benchmark, 2)  # K: trial episodes per task before adapting
    _h = BENCHMARKS[benchmark].horizon if benchmark in BENCHMARKS else 1  # (not a key)
    horizon = _p.get("horizon", _h)  # H: steps per episode (the benchmark's horizon)
    n_tasks = _p.get("n_tasks", 8)  # N: meta-training tasks per iteration
    n_iterations = _p.get("n_iterations", 100)  # iterations of Algorithm 1's outer loop
    inner_lr = 0.1  # α of eqs. (5)/(17): the adaptation step size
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
    replay_meta_updates = _p.get("replay_meta_updates", 0)  # extra θ steps from D (0: Alg. 1)
    replay_capacity = 2000  # task sequences kept in D
    explore_weight = 1.0  # weight of J^SAC(θ) on the trial states (trains the exploring policy)
    bootstrap_across_episodes = True  # a task's episodes form one MDP for the critic (RL²-like)
    finite_horizon = _p.get("finite_horizon", False)  # the horizon's last step is terminal
    sequence_clock = _p.get("sequence_clock", False)  # observe the fraction of the sequence left
    target_encoder = _p.get("target_encoder", False)  # V̂'s bootstrap contexts from a slow φ copy
    twin_q = _p.get("twin_q", False)  # two critics, their minimum as Q (SAC's clipped double Q)
    max_grad_norm = 10.0  # gradient-norm clip for every update (0 disables)
    hidden = _p.get("hidden", (256, 256))  # hidden widths of π, Q and V
    context_dim = _p.get("context_dim", 32)  # LSTM size = context size
    embed_dim = _p.get("embed_dim", 32)  # transition embedding size
    encoder_forget_bias = 1.0  # initial LSTM forget-gate bias (open gate: longer memory)
    eval_every = _p.get("eval_every", 10)  # evaluate on the meta-test tasks every E iterations
    n_eval_tasks = _p.get("n_eval_tasks", 8)  # held-out tasks per evaluation
    eval_deterministic = True  # test phase of evaluations acts with the mean action
    checkpoint_every = _p.get("checkpoint_every", 10)  # atomic checkpoint every M iterations
    checkpoint_dir = None  # None: the file observer's run directory (no checkpoints without one)
    resume = None  # a run directory (or checkpoint file) to continue from
    env_kwargs = {}  # passed to gymnasium.make, e.g. {"close_loophole": True} for nav2d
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
