"""Where an iteration's time goes, and how close its parts run to their limits: one process.

    python -m kshot_paper.bench [--quick] [--out runs/bench.json]      (``make bench``)
    python -m kshot_paper.bench --device cuda                         (the device check)

Every row is measured in this process, as the median of several repeats, in CPU seconds of the
process (``time.process_time``; wall-clock figures go into the JSON too): on a machine that
other jobs share, wall time measures the others as well. The sampling and meta-gradient rows
time their numerator and denominator alternately within a repeat and report the median of the
per-repeat ratios, so that slow drifts in the load cancel; the ratios between the trainer rows
(3-6) divide medians measured one after the other. The rows (JSON ``rows``, by ``row`` name, so
that runs compare across commits):

1. ``sampling/<benchmark>``: environment steps per second of the trial-phase sampler
   (:func:`~kshot_paper.sampler.sample_phase` over N = 20 tasks in lockstep, K trial episodes of
   H steps, the LSTM context and the policy computed for all tasks every step, networks of the
   benchmark's ``quick`` preset), divided by the bare environment's ``env.step`` rate with
   precomputed actions (gymnasium's HalfCheetah-v5 and Ant-v5 for the MuJoCo benchmarks, our own
   Navigation2D for nav2d). 1.0 would mean the sampler costs nothing beyond the physics.
2. ``meta_gradient``: one meta-gradient for N = 20 tasks — θ'_i = U(θ, D_i) by eq. (17) on the
   K·H = 400 trial states of each task, the critic outer objective on the H = 200 test states,
   ``backward()`` to θ — divided by one first-order policy gradient (∇_θ of eq. (17)'s soft value
   at θ) on the same 20 × 400 trial states. The plain per-task loop
   (:func:`~kshot_paper.adaptation.adapt_tasks_reference`) is timed alongside.
3. ``iteration/cheetah_dir``, ``iteration/ant_dir``: seconds of one ``iterate`` of the quick
   preset (after a warm-up iteration) plus one evaluation divided by ``eval_every``, and the
   seconds and share of each part: ``critic`` (the L^Q + L^V steps), ``replay_meta`` (the
   meta-updates from D), ``sampling`` (trial and test phases), ``replay_batch`` (drawing
   batches from D and recomputing their contexts), ``evaluation``, ``other``. Ant's row has
   ``vs_cheetah_dir``, its iteration over cheetah's.
4. ``critic_update/cheetah_dir``, ``critic_update/ant_dir``: one critic step (a batch drawn
   from D, contexts recomputed, L^Q + L^V, eqs. 9-10) of the same trainers: per step, per
   sequence and ``per_transition_us`` (per valid transition of the drawn batch). Ant's row has
   ``per_transition_vs_cheetah_dir``.
5. ``sac_reference``: one update of plain SAC (2×256 MLPs, batch 256, two Q critics) in this
   process, and ``critic_vs_sac``: the critic step, and an iteration per environment step, in
   units of that update.
6. ``matmul_peak``: GFLOP/s of a bare product of the critic's shapes (``addmm``, 1,200 × 256 by
   256 × 256), and ``critic_fraction/<benchmark>``: the critic step's matrix-product FLOPs per
   second of the whole step, as a fraction of it (``critic_products_fraction``: per second spent
   in the products' kernels, from the share of the step that torch's profiler finds in them,
   ``critic_products_share_of_step``).

7. ``updates/<benchmark>/<preset>`` for the long and strong presets: the update loop of one
   iteration as ``iterate`` runs it (the critic steps on the preset's batches, a fresh encoding
   every ``encoder_every`` steps, and the replay meta-updates), timed on a block of its steps
   after a short warm-up iteration fills D: ``critic_updates_per_s`` (the critic steps alone),
   ``meta_update_ms`` and ``update_loop_s`` (the preset's ``critic_updates`` and
   ``replay_meta_updates`` at those rates: what an iteration spends on updates).

8. ``critic_kernels/<benchmark>`` and ``critic_fixed_cost/<benchmark>``
   (:mod:`kshot_paper.critic_cost`): the quick critic step's operators under the profiler, each
   product shape's fraction of the bare peak and the ``ceiling`` the step would reach with
   everything but its products and LSTM free; and its CPU time fitted as fixed + slope ·
   transitions over several horizons, with ``critic_fixed_cost/ant_dir_vs_cheetah_dir``: the
   per-transition ratio the fits give, and the fixed cost Ant's step would need for 1.25; and
   ``critic_fixed_cost/<benchmark>/strong``: the strong preset's critic step on 256, 128 and
   64 independent transitions, fitted the same way.

``--quick`` runs fewer repeats and iterations (a check that the table builds, numbers noisier).

``--device cuda`` runs instead the device check (``device_rows``) against the CPU, in a few
minutes: 7. ``device/compare/ant_dir``: one critic update and one meta-update from the same
state on the same batch (Ant sequences of mixed lengths) on both devices, the relative error of
every loss and gradient; 8. ``device/paper_iteration/cheetah_dir``: two paper-preset iterations
timed on each (wall clock); 9. ``device/smoke``: the smoke preset end to end on the device for
every benchmark, each resumed from its checkpoint on the CPU.
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import platform
import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

import kshot_paper  # noqa: F401  (registers the benchmarks)
from kshot_paper import adaptation
from kshot_paper.config import PAPER_TRIALS, PRESETS, resolved_config
from kshot_paper.envs.tasks import BENCHMARKS, make_env, meta_split
from kshot_paper.envs.throughput import BASE_ENVS
from kshot_paper.networks import ContextEncoder, QNetwork, SquashedGaussianPolicy
from kshot_paper.sampler import EncoderContext, PhaseSpec, sample_phase

N_TASKS = 20  # tasks per sampler phase and per meta-gradient
TARGETS = {  # row -> (key, comparison, bound), the targets set for the rows
    "sampling/cheetah_vel": ("ratio", ">=", 0.8),
    "meta_gradient": ("ratio", "<=", 3.0),
    "iteration/ant_dir": ("vs_cheetah_dir", "<=", 1.3),
    "critic_update/ant_dir": ("per_transition_vs_cheetah_dir", "<=", 1.25),
    "critic_fixed_cost/ant_dir_vs_cheetah_dir": ("ratio", "<=", 1.25),
    "critic_kernels/cheetah_dir": ("ceiling", ">=", 0.8),
    "matmul_peak": ("critic_fraction/cheetah_dir", ">=", 0.8),
    "device/compare/ant_dir": ("max_relative_error", "<=", 1e-4),
}


# --------------------------------------------------------------------------- timing helpers


class Stopwatch:
    """CPU seconds of this process (``time.process_time``) and wall seconds of a block.

    Rates and ratios use the CPU seconds: other processes on the machine take wall time from
    this one but not CPU time (they still share caches and memory bandwidth, so numbers from a
    loaded machine stay noisier than from an idle one). Wall seconds are recorded alongside.
    """

    def __init__(self):
        self.cpu = self.wall = 0.0

    def __enter__(self) -> Stopwatch:
        self._cpu, self._wall = time.process_time(), time.perf_counter()
        return self

    def __exit__(self, *exc) -> None:
        self.cpu += time.process_time() - self._cpu
        self.wall += time.perf_counter() - self._wall


def timed(fn: Callable[[], object]) -> Stopwatch:
    """The stopwatch of one call of ``fn``."""
    with Stopwatch() as watch:
        fn()
    return watch


def bare_step_rate(env: gym.Env, steps: int, seed: int = 0) -> Stopwatch:
    """Time ``steps`` calls of ``env.step`` with precomputed actions (resets not timed)."""
    space = env.action_space
    rng = np.random.default_rng(seed)
    actions = rng.uniform(space.low, space.high, size=(steps, *space.shape)).astype(space.dtype)
    env.reset(seed=seed)
    watch = Stopwatch()
    done = False
    i = 0
    while i < steps:
        if done:
            env.reset()
        with watch:
            while i < steps:
                _, _, terminated, truncated, _ = env.step(actions[i])
                i += 1
                if terminated or truncated:
                    done = True
                    break
    return watch


def median(values) -> float:
    return float(statistics.median(values))


def net_sizes(benchmark: str) -> dict:
    """Network sizes of the benchmark's ``quick`` preset."""
    row = PRESETS[benchmark]["quick"]
    return {"hidden": tuple(row["hidden"]), "context_dim": row["context_dim"],
            "embed_dim": row["embed_dim"]}


# --------------------------------------------------------------------------- rows


def sampling_row(benchmark: str, repeats: int, n_tasks: int = N_TASKS) -> dict:
    """Trial-phase sampler steps/s over the bare env's steps/s (see the module docstring)."""
    spec = BENCHMARKS[benchmark]
    trials, horizon = PAPER_TRIALS[benchmark], spec.horizon
    sizes = net_sizes(benchmark)
    torch.manual_seed(0)
    envs = [make_env(benchmark, disable_env_checker=True) for _ in range(n_tasks)]
    obs_dim = envs[0].observation_space.shape[0]
    act_dim = envs[0].action_space.shape[0]
    low, high = envs[0].action_space.low, envs[0].action_space.high
    encoder = ContextEncoder(obs_dim, act_dim, sizes["context_dim"], sizes["embed_dim"])
    policy = SquashedGaussianPolicy(obs_dim, sizes["context_dim"], act_dim, low, high,
                                    sizes["hidden"])
    train_tasks = meta_split(benchmark)[0]
    tasks = [train_tasks[i % len(train_tasks)] for i in range(n_tasks)]
    g = torch.Generator().manual_seed(0)

    def noise(n):
        return torch.randn(n, act_dim, generator=g)

    if BASE_ENVS[benchmark] is None:
        bare_env, bare_id = make_env(benchmark, disable_env_checker=True), spec.env_id
    else:
        bare_id, kwargs = BASE_ENVS[benchmark]
        bare_env = gym.make(bare_id, disable_env_checker=True, **kwargs)
    bare_steps = min(trials * horizon * n_tasks, 4000)

    def run_sampler(rep: int) -> tuple[int, Stopwatch]:
        source = EncoderContext(encoder)
        context, state = source.initial(n_tasks)
        seeds = np.arange(trials * n_tasks).reshape(trials, n_tasks) + 1000 * (rep + 1)
        spec = PhaseSpec(trials, horizon, seeds, noise, tasks)
        with Stopwatch() as watch:
            phase, _, _ = sample_phase(envs, policy, source, state, context, spec)
        return phase.n_steps, watch

    run_sampler(-1)  # warm-up (first-call allocations, MuJoCo caches)
    bare_step_rate(bare_env, 200)
    sampler, bare, ratios, wall_ratios = [], [], [], []
    for rep in range(repeats):
        b = bare_step_rate(bare_env, bare_steps, seed=rep)
        steps, s = run_sampler(rep)
        sampler.append(steps / s.cpu)
        bare.append(bare_steps / b.cpu)
        ratios.append(sampler[-1] / bare[-1])
        wall_ratios.append((steps / s.wall) / (bare_steps / b.wall))
    return {"row": f"sampling/{benchmark}", "n_tasks": n_tasks, "trials": trials,
            "horizon": horizon, "hidden": list(sizes["hidden"]), "bare_env": bare_id,
            "sampler_steps_per_s": median(sampler), "bare_steps_per_s": median(bare),
            "ratio": median(ratios), "ratio_wall_clock": median(wall_ratios),
            "repeats": repeats,
            "lockstep_step_us": sampler_breakdown(envs, policy, encoder, trials, horizon, tasks,
                                                  noise)}


class _TimedEnv(gym.Wrapper):
    def __init__(self, env, clock):
        super().__init__(env)
        self.clock = clock

    def step(self, action):
        with self.clock:
            return self.env.step(action)


def sampler_breakdown(envs, policy, encoder, trials, horizon, tasks, noise) -> dict:
    """Wall µs per lockstep step of one instrumented trial phase: in ``env.step``, in the policy
    forward, in the encoder update, and the rest (the sampler's own bookkeeping and the
    instrumentation). Where the sampler's time goes, not how fast it is."""
    clocks = {name: Stopwatch() for name in ("env", "policy", "encoder")}

    class TimedEncoderContext(EncoderContext):
        def update(self, *args):
            with clocks["encoder"]:
                return super().update(*args)

    def act(obs, context, eps):
        with clocks["policy"]:
            return policy(obs, context, eps)

    timed_envs = [_TimedEnv(env, clocks["env"]) for env in envs]
    source = TimedEncoderContext(encoder)
    context, state = source.initial(len(envs))
    seeds = np.arange(trials * len(envs)).reshape(trials, len(envs))
    spec = PhaseSpec(trials, horizon, seeds, noise, tasks)
    with Stopwatch() as total:
        phase, _, _ = sample_phase(timed_envs, act, source, state, context, spec)
    steps = trials * horizon
    out = {name: 1e6 * c.wall / steps for name, c in clocks.items()}
    out["other"] = 1e6 * total.wall / steps - sum(out.values())
    out["env_steps_per_lockstep_step"] = phase.n_steps / steps
    return out


def meta_gradient_row(repeats: int, n_tasks: int = N_TASKS) -> dict:
    """One meta-gradient over one first-order policy gradient (see the module docstring)."""
    benchmark = "cheetah_vel"
    sizes = net_sizes(benchmark)
    env = make_env(benchmark)
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    low, high = env.action_space.low, env.action_space.high
    ctx_dim, horizon = sizes["context_dim"], BENCHMARKS[benchmark].horizon
    m = PAPER_TRIALS[benchmark] * horizon
    torch.manual_seed(0)
    policy = SquashedGaussianPolicy(obs_dim, ctx_dim, act_dim, low, high, sizes["hidden"])
    q_net = QNetwork(obs_dim, act_dim, ctx_dim, sizes["hidden"])
    g = torch.Generator().manual_seed(1)

    def data(steps):
        return (torch.randn(n_tasks, steps, obs_dim, generator=g),
                torch.randn(n_tasks, steps, ctx_dim, generator=g),
                torch.randn(n_tasks, steps, act_dim, generator=g),
                torch.ones(n_tasks, steps, dtype=torch.bool))

    trial, test = data(m), data(horizon)
    inner_lr, alpha_temp = 0.1, 0.2

    def meta_gradient(adapt_fn):
        def run():
            policy.zero_grad(set_to_none=True)
            obs, ctx, eps, mask = trial
            params = adapt_fn(adaptation.AdaptationStep(policy, q_net, inner_lr, alpha_temp),
                              adaptation.TrialBuffers(obs, ctx, eps, mask))
            j = adaptation.critic_meta_objective(params, policy, q_net, *test[:3], alpha_temp,
                                                 mask=test[3])
            (-j).backward()
        return run

    def first_order():
        policy.zero_grad(set_to_none=True)
        obs, ctx, eps, mask = trial
        j = adaptation.reparam_adaptation_objective(
            dict(policy.named_parameters()), policy, q_net, obs.reshape(-1, obs_dim),
            ctx.reshape(-1, ctx_dim), eps.reshape(-1, act_dim), alpha_temp, mask.reshape(-1))
        (-j).backward()

    fast, loop = meta_gradient(adaptation.adapt_tasks), meta_gradient(
        adaptation.adapt_tasks_reference)
    for fn in (fast, loop, first_order):
        fn()  # warm-up
    t_fast, t_loop, t_fo = [], [], []
    for _ in range(repeats):
        t_fo.append(timed(first_order).cpu)
        t_fast.append(timed(fast).cpu)
        t_loop.append(timed(loop).cpu)
    return {"row": "meta_gradient", "n_tasks": n_tasks, "trial_states": m,
            "test_states": horizon, "hidden": list(sizes["hidden"]),
            "meta_gradient_s": median(t_fast), "reference_loop_s": median(t_loop),
            "first_order_s": median(t_fo),
            "ratio": median(f / fo for f, fo in zip(t_fast, t_fo, strict=True)),
            "reference_ratio": median(lp / fo for lp, fo in zip(t_loop, t_fo, strict=True)),
            "repeats": repeats}


def trainer_config(benchmark: str, preset: str = "quick", **updates) -> dict:
    """The resolved sacred config of ``<benchmark> <preset>`` (with ``updates``)."""
    return resolved_config([benchmark, preset], updates)


ITERATION_PARTS = ("critic", "replay_meta", "sampling", "replay_batch", "evaluation")


def iteration_row(trainer, benchmark: str, iterations: int) -> dict:
    """Seconds of one ``iterate`` of ``trainer`` and where they go (see the module docstring).

    The trainer's methods are wrapped in stopwatches for the timed iterations: ``critic`` is
    :meth:`critic_update`, ``replay_meta`` :meth:`replay_meta_update`, ``sampling`` the trial
    and test phases, ``replay_batch`` drawing the batches and recomputing their contexts;
    ``evaluation`` is one :meth:`evaluate` divided by ``eval_every``; ``other`` is the rest
    (the adaptation step, the meta-update, the critic check, storing the sequences).
    """
    cfg = trainer.cfg
    clocks = {part: Stopwatch() for part in ITERATION_PARTS}
    wrapped = {"critic_update": "critic", "replay_meta_update": "replay_meta",
               "sample_trials": "sampling", "run_adapted": "sampling",
               "replay_batch": "replay_batch"}

    def clocked(fn, clock):
        def call(*args, **kwargs):
            with clock:
                return fn(*args, **kwargs)
        return call

    for name, part in wrapped.items():
        setattr(trainer, name, clocked(getattr(trainer, name), clocks[part]))
    cpu, wall, steps = [], [], []
    try:
        for _ in range(iterations):
            before = trainer.env_steps
            watch = timed(trainer.iterate)
            cpu.append(watch.cpu)
            wall.append(watch.wall)
            steps.append(trainer.env_steps - before)
    finally:
        for name in wrapped:
            delattr(trainer, name)  # back to the class's methods
    evaluation = timed(trainer.evaluate).cpu / cfg["eval_every"]
    seconds = {part: clocks[part].cpu / iterations for part in ITERATION_PARTS[:-1]}
    seconds["evaluation"] = evaluation
    total = sum(cpu) / iterations + evaluation
    seconds["other"] = total - sum(seconds.values())
    return {"row": f"iteration/{benchmark}", "config": f"{benchmark} {cfg['preset']}",
            "iterations_timed": iterations, "iteration_s": total,
            "iteration_wall_s": sum(wall) / iterations + evaluation,
            "env_steps_per_iteration": sum(steps) / iterations,
            "seconds": seconds, "share": {k: v / total for k, v in seconds.items()},
            "critic_updates_per_iteration": cfg["critic_updates"],
            "replay_meta_updates_per_iteration": cfg["replay_meta_updates"]}


MATMUL_OPS = {"aten::mm", "aten::addmm", "aten::bmm", "aten::baddbmm",
              "aten::mkldnn_rnn_layer", "aten::mkldnn_rnn_layer_backward"}


def critic_step_flops(trainer) -> tuple[float, float]:
    """One critic step (:meth:`replay_batch` + :meth:`critic_update`), counted: its
    floating-point operations in matrix products (the MLPs as torch's flop counter sees them,
    the LSTM's gate products, run by one fused kernel the counter does not see, by hand; forward
    and backward), and the share of the step's operator time that torch's profiler finds in
    those products' kernels."""
    from torch.profiler import ProfilerActivity, profile
    from torch.utils.flop_counter import FlopCounterMode

    from kshot_paper.critic_cost import lstm_flops

    state = copy.deepcopy(trainer.state_dict())
    with FlopCounterMode(display=False) as counter:
        batch, ctx_all = trainer.replay_batch()
        trainer.critic_update(batch, ctx_all)
    trainer.load_state_dict(copy.deepcopy(state))
    flops = float(counter.get_total_flops())
    flops += lstm_flops(trainer, batch)  # the fused LSTM kernel the counter does not see
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        batch, ctx_all = trainer.replay_batch()
        trainer.critic_update(batch, ctx_all)
    trainer.load_state_dict(state)  # the counted steps leave no trace
    events = prof.key_averages()
    matmul_us = sum(e.self_cpu_time_total for e in events if e.key in MATMUL_OPS)
    # a share of the profiled operators' time: the profiler's clock is the wall clock, which
    # other processes on a loaded machine stretch, so no absolute time is taken from it
    return flops, matmul_us / sum(e.self_cpu_time_total for e in events)


def critic_update_row(trainer, benchmark: str, repeats: int) -> dict:
    """One critic step of ``trainer`` (a batch drawn from D, its contexts recomputed, L^Q + L^V):
    CPU time per step, per sequence and per valid transition of the drawn batch."""
    steps, per_transition, slots, valid = [], [], [], []
    batch_sequences = trainer.cfg["batch_sequences"]

    def step():
        batch, ctx_all = trainer.replay_batch()
        trainer.critic_update(batch, ctx_all)
        return batch

    step()
    for _ in range(repeats):
        with Stopwatch() as watch:
            batch = step()
        n = int(batch["mask"].sum())
        steps.append(watch.cpu)
        per_transition.append(watch.cpu / n)
        slots.append(batch["mask"].numel())
        valid.append(n)
    flops, matmul_share = critic_step_flops(trainer)
    stored = trainer.replay.lengths[: len(trainer.replay)]
    return {"row": f"critic_update/{benchmark}", "batch_sequences": batch_sequences,
            "max_sequence_length": trainer.replay.max_len,
            "stored_sequence_length_mean": float(stored.mean()),
            "valid_transitions_per_batch": median(valid), "slots_per_batch": median(slots),
            "step_s": median(steps), "per_sequence_ms": 1e3 * median(steps) / batch_sequences,
            "per_transition_us": 1e6 * median(per_transition),
            "matmul_gflop_per_step": flops / 1e9, "matmul_share_of_step": matmul_share,
            "repeats": repeats}


def sac_reference_row(repeats: int, updates: int = 20, obs_dim: int = 20, act_dim: int = 6,
                      hidden=(256, 256), batch: int = 256) -> dict:
    """One update of plain SAC (two Q critics and their targets, a tanh-Gaussian policy, fixed
    α, Adam as the trainer's; 2×256 MLPs, batch 256 of HalfCheetah's sizes): the unit the critic
    step and an iteration are measured in."""
    from kshot_paper.networks import TwinQNetwork, soft_update
    from kshot_paper.trainer_state import adam

    torch.manual_seed(0)
    policy = SquashedGaussianPolicy(obs_dim, 0, act_dim, [-1.0] * act_dim, [1.0] * act_dim,
                                    hidden)
    q_net = TwinQNetwork(obs_dim, act_dim, 0, hidden)
    q_target = copy.deepcopy(q_net).requires_grad_(False)
    pi_opt, q_opt = adam(policy.parameters(), 3e-4), adam(q_net.parameters(), 3e-4)
    g = torch.Generator().manual_seed(1)
    obs, next_obs = torch.randn(batch, obs_dim, generator=g), torch.randn(batch, obs_dim,
                                                                         generator=g)
    act, rew = torch.rand(batch, act_dim, generator=g) * 2 - 1, torch.randn(batch, generator=g)
    not_done, ctx, alpha, gamma = torch.ones(batch), torch.zeros(batch, 0), 0.2, 0.99

    def update():
        with torch.no_grad():
            a2, lp2, _ = policy(next_obs, ctx, torch.randn(batch, act_dim, generator=g))
            target = rew + gamma * not_done * (q_target(next_obs, a2, ctx) - alpha * lp2)
        loss_q = sum(((q - target) ** 2).mean() for q in q_net.heads(obs, act, ctx))
        q_opt.zero_grad(set_to_none=True)
        loss_q.backward()
        q_opt.step()
        a_new, lp, _ = policy(obs, ctx, torch.randn(batch, act_dim, generator=g))
        loss_pi = (alpha * lp - q_net(obs, a_new, ctx)).mean()
        pi_opt.zero_grad(set_to_none=True)
        loss_pi.backward()
        pi_opt.step()
        soft_update(q_target, q_net, 0.005)

    def many():
        for _ in range(updates):
            update()

    many()
    per_update = median(timed(many).cpu / updates for _ in range(repeats))
    return {"row": "sac_reference", "hidden": list(hidden), "batch": batch, "obs_dim": obs_dim,
            "act_dim": act_dim, "update_s": per_update, "repeats": repeats}


def matmul_peak_row(repeats: int, rows: int = 1200, width: int = 256) -> dict:
    """GFLOP/s of a bare ``addmm`` of the critic's hidden-layer shape (the cheetah quick
    batch, 2 × 600 transitions, through a 256 × 256 layer) in this process."""
    g = torch.Generator().manual_seed(0)
    x, w, b = (torch.randn(rows, width, generator=g), torch.randn(width, width, generator=g),
               torch.randn(width, generator=g))
    calls = 200

    def products():
        for _ in range(calls):
            torch.addmm(b, x, w)

    products()
    t = median(timed(products).cpu for _ in range(repeats)) / calls
    return {"row": "matmul_peak", "shape": [rows, width, width],
            "gflop_per_s": 2 * rows * width * width / t / 1e9, "repeats": repeats}


def trainer_rows(iterations: int, repeats: int,
                 benchmarks=("cheetah_dir", "ant_dir"), preset: str = "quick") -> list[dict]:
    """``iteration/*`` and ``critic_update/*`` per benchmark, then ``sac_reference``,
    ``critic_vs_sac`` and ``matmul_peak``, which relate them (the module docstring)."""
    from kshot_paper.trainer import KShotTrainer

    threads = torch.get_num_threads()
    iteration, critic = {}, {}
    for benchmark in benchmarks:
        trainer = KShotTrainer(trainer_config(benchmark, preset))
        trainer.iterate()  # warm-up: the first sequences in D, first-call allocations
        iteration[benchmark] = iteration_row(trainer, benchmark, iterations)
        critic[benchmark] = critic_update_row(trainer, benchmark, 10 * repeats)
    first = benchmarks[0]
    for benchmark in benchmarks[1:]:
        iteration[benchmark][f"vs_{first}"] = (iteration[benchmark]["iteration_s"]
                                              / iteration[first]["iteration_s"])
        critic[benchmark][f"per_transition_vs_{first}"] = (
            critic[benchmark]["per_transition_us"] / critic[first]["per_transition_us"])
    sac = sac_reference_row(repeats)
    vs_sac = {"row": "critic_vs_sac", "sac_update_s": sac["update_s"]}
    peak = matmul_peak_row(repeats)
    for benchmark in benchmarks:
        it, cr = iteration[benchmark], critic[benchmark]
        vs_sac[benchmark] = {
            "critic_step_in_sac_updates": cr["step_s"] / sac["update_s"],
            "iteration_in_sac_updates_per_env_step":
                it["iteration_s"] / sac["update_s"] / it["env_steps_per_iteration"]}
        achieved = cr["matmul_gflop_per_step"] / cr["step_s"]
        peak[f"critic_gflop_per_s/{benchmark}"] = achieved
        peak[f"critic_fraction/{benchmark}"] = achieved / peak["gflop_per_s"]
        # the products alone (profiled; the rest of the step is elementwise work, the
        # optimizers and the dispatch of ~400 small operations)
        in_products = achieved / cr["matmul_share_of_step"]
        peak[f"critic_products_fraction/{benchmark}"] = in_products / peak["gflop_per_s"]
        peak[f"critic_products_share_of_step/{benchmark}"] = cr["matmul_share_of_step"]
    torch.set_num_threads(threads)  # the trainer set its own (torch_threads), as did the rows
    return [*iteration.values(), *critic.values(), sac, vs_sac, peak]


def updates_row(benchmark: str, preset: str, block: int, **sizes) -> dict:
    """``updates/<benchmark>/<preset>`` (the module docstring): ``block`` critic steps of the
    preset's update loop, then as many replay meta-updates, each timed as the loop runs them
    (CPU seconds, this process); ``sizes`` override the preset's (the tests shrink it)."""
    from kshot_paper.trainer import KShotTrainer

    cfg = trainer_config(benchmark, preset, **sizes)
    # the warm-up iteration only fills D: the shapes are the preset's, its loop is cut short
    trainer = KShotTrainer({**cfg, "critic_updates": 2, "replay_meta_updates": 1})
    trainer.iterate()
    every = cfg["encoder_every"]

    def critic(u):
        if cfg["batch_transitions"]:
            return trainer.transition_updates(False, reuse=u % every > 0)
        return trainer.critic_update(*trainer.replay_batch())

    # on whole sequences the loop's meta-update reuses the critic step's batch: drawn untimed
    drawn = [] if cfg["batch_transitions"] else [trainer.replay_batch() for _ in range(block)]

    def meta(u):
        if cfg["batch_transitions"]:
            return trainer.transition_updates(True, reuse=u % every > 0)
        return trainer.replay_meta_update(*drawn[u])

    critic(0)
    with Stopwatch() as critic_watch:
        for u in range(block):
            critic(u)
        trainer.checks.flush()  # the iteration's own read of the checks' flags
    with Stopwatch() as meta_watch:
        for u in range(block):
            meta(u)
        trainer.checks.flush()
    per_critic = critic_watch.cpu / block
    # with transition batches a meta step is a critic step and a θ step on the same draw
    per_meta = meta_watch.cpu / block - (per_critic if cfg["batch_transitions"] else 0.0)
    loop = cfg["critic_updates"] * per_critic + cfg["replay_meta_updates"] * per_meta
    return {"row": f"updates/{benchmark}/{preset}", "critic_updates": cfg["critic_updates"],
            "replay_meta_updates": cfg["replay_meta_updates"],
            "batch_transitions": cfg["batch_transitions"], "encoder_every": every,
            "critic_updates_per_s": 1 / per_critic, "critic_step_ms": 1e3 * per_critic,
            "meta_update_ms": 1e3 * per_meta, "update_loop_s": loop, "block": block}


# --------------------------------------------------------------------------- device check


def _relative_error(a: torch.Tensor, b: torch.Tensor) -> float:
    a, b = a.detach().double().cpu(), b.detach().double().cpu()
    return float((a - b).norm() / b.norm().clamp_min(1e-30))


def fixed_batch_updates(trainer, state: dict, batch: dict) -> dict[str, torch.Tensor]:
    """From ``state``, one critic update and one replay meta-update of ``trainer`` on ``batch``:
    their losses and the (clipped) gradients they stepped with, on the CPU."""
    out = {}
    batch = {k: v.to(trainer.device) for k, v in batch.items()}
    seq = (batch["obs"], batch["act"], batch["rew"], batch["next_obs"], batch["lengths"])
    trainer.load_state_dict(copy.deepcopy(state))
    losses = trainer.critic_update(batch, trainer.encoder.sequence(*seq))
    for net in ("q_net", "v_net", "encoder"):
        for name, p in getattr(trainer, net).named_parameters():
            out[f"critic grad {net}.{name}"] = p.grad.detach().cpu()
    trainer.load_state_dict(copy.deepcopy(state))
    losses.update(trainer.replay_meta_update(batch, trainer.encoder.sequence(*seq).detach()))
    for name, p in trainer.policy.named_parameters():
        out[f"meta grad policy.{name}"] = p.grad.detach().cpu()
    out.update({k: torch.as_tensor(v).detach().cpu() for k, v in losses.items()})
    return out


def device_rows(device: str, reference: str = "cpu", benchmark: str = "ant_dir",
                compare_preset: str = "quick", time_preset: str = "paper",
                smoke_benchmarks=tuple(BENCHMARKS)) -> list[dict]:
    """``--device``: the same updates on ``reference`` and ``device``, paper-preset iterations
    timed on both, and the smoke preset end to end on ``device`` (module docstring, rows 7-9)."""
    from kshot_paper.replay import concat_phases
    from kshot_paper.train import ex  # the experiment with its main
    from kshot_paper.trainer import KShotTrainer

    threads = torch.get_num_threads()
    rows = []
    # 1. a fixed batch (sequences of mixed lengths on Ant), the same state on both devices
    ref = KShotTrainer(trainer_config(benchmark, compare_preset, device=reference))
    for _ in range(2):  # fill D by sampling only
        tasks = ref.sample_tasks(ref.cfg["n_tasks"])
        trial, carry = ref.sample_trials(ref.envs, tasks)
        test = ref.run_adapted(ref.envs, ref.adapt(trial, create_graph=False), carry)
        feats = np.stack([ref.envs[0].unwrapped.task_features(t) for t in tasks])
        ref.replay.add(concat_phases(trial.on_host(), test.on_host()), feats)
    state = copy.deepcopy(ref.state_dict())
    batch = ref.replay.sample(ref.cfg["batch_sequences"], np.random.default_rng(0))
    other = KShotTrainer(trainer_config(benchmark, compare_preset, device=device))
    want = fixed_batch_updates(ref, state, batch)
    got = fixed_batch_updates(other, state, batch)
    errors = {k: _relative_error(got[k], want[k]) for k in want}
    worst = max(errors, key=errors.get)
    rows.append({"row": f"device/compare/{benchmark}", "device": str(other.device),
                 "reference": str(ref.device), "config": f"{benchmark} {compare_preset}",
                 "lengths": batch["lengths"].tolist(), "max_relative_error": errors[worst],
                 "worst": worst, "relative_errors": errors})
    # 2. paper-preset iterations on both devices, wall-clock (the GPU's work is not CPU time)
    timing = {"row": f"device/{time_preset}_iteration/cheetah_dir",
              "config": f"cheetah_dir {time_preset}"}
    for name in (reference, device):
        trainer = KShotTrainer(trainer_config("cheetah_dir", time_preset, device=name))
        walls = []
        for _ in range(2):
            with Stopwatch() as watch:
                trainer.iterate()
                if trainer.device.type == "cuda":
                    torch.cuda.synchronize()
            walls.append(watch.wall)
        timing[f"{name}_first_s"], timing[f"{name}_second_s"] = walls
    timing["speedup"] = timing[f"{reference}_second_s"] / timing[f"{device}_second_s"]
    rows.append(timing)
    # 3. the smoke preset end to end on the device, resumed from its checkpoint on the reference
    smoke = {"row": "device/smoke", "device": device}
    for name in smoke_benchmarks:
        with tempfile.TemporaryDirectory() as tmp:
            updates = {"progress": False, "device": device, "checkpoint_dir": tmp}
            run = ex.run(named_configs=[name, "smoke"], config_updates=updates,
                         options={"--loglevel": "ERROR"})
            again = ex.run(named_configs=[name, "smoke"],
                           config_updates={**updates, "device": reference, "resume": tmp},
                           options={"--loglevel": "ERROR"})
        smoke[name] = {"status": run.status, "test_return": run.result,
                       "resumed_on": reference, "resumed_status": again.status}
    rows.append(smoke)
    torch.set_num_threads(threads)
    return rows


# --------------------------------------------------------------------------- the table


def verdict(row: dict) -> str:
    target = TARGETS.get(row["row"])
    if target is None:
        return ""
    key, op, bound = target
    if key not in row:
        return ""
    ok = row[key] >= bound if op == ">=" else row[key] <= bound
    return f"{'met' if ok else 'NOT met'} ({op} {bound:g})"


def summary(row: dict) -> str:
    name = row["row"]
    if name.startswith("sampling/"):
        us = row["lockstep_step_us"]
        return (f"{row['sampler_steps_per_s']:7,.0f} steps/s vs {row['bare_env'].split('/')[-1]} "
                f"{row['bare_steps_per_s']:7,.0f} -> ratio {row['ratio']:.2f}; per lockstep step "
                f"env {us['env']:.0f} us, nets {us['policy'] + us['encoder']:.0f}, "
                f"rest {us['other']:.0f}")
    if name == "meta_gradient":
        return (f"{1e3 * row['meta_gradient_s']:.0f} ms vs first-order "
                f"{1e3 * row['first_order_s']:.0f} ms -> ratio {row['ratio']:.2f} "
                f"(plain loop {1e3 * row['reference_loop_s']:.0f} ms, "
                f"{row['reference_ratio']:.2f})")
    if name.startswith("iteration/"):
        parts = ", ".join(f"{k} {100 * v:.0f}%" for k, v in row["share"].items())
        vs = "".join(f" ({v:.2f}x {k[3:]})" for k, v in row.items() if k.startswith("vs_"))
        return f"{row['iteration_s']:.2f} s/it{vs}: {parts}"
    if name.startswith("critic_update/"):
        vs = "".join(f" ({v:.2f}x {k[len('per_transition_vs_'):]})" for k, v in row.items()
                     if k.startswith("per_transition_vs_"))
        return (f"{1e3 * row['step_s']:.1f} ms per step, "
                f"{row['valid_transitions_per_batch']:.0f} transitions: "
                f"{row['per_transition_us']:.1f} us/transition{vs}")
    if name.startswith("updates/"):
        return (f"{row['critic_updates_per_s']:.0f} critic updates/s "
                f"({row['critic_step_ms']:.1f} ms), meta-update {row['meta_update_ms']:.1f} ms: "
                f"{row['critic_updates']} + {row['replay_meta_updates']} an iteration take "
                f"{row['update_loop_s']:.1f} s")
    if name == "sac_reference":
        return f"{1e3 * row['update_s']:.2f} ms per SAC update (2x256, batch {row['batch']})"
    if name == "critic_vs_sac":
        return "; ".join(f"{k}: critic step = {v['critic_step_in_sac_updates']:.2f} SAC updates, "
                         f"iteration = {v['iteration_in_sac_updates_per_env_step']:.2f} per env "
                         "step" for k, v in row.items() if isinstance(v, dict))
    if name == "matmul_peak":
        fractions = ", ".join(f"{k.split('/')[1]} {v:.2f}" for k, v in row.items()
                              if k.startswith("critic_fraction/"))
        products = ", ".join(f"{k.split('/')[1]} {v:.2f}" for k, v in row.items()
                             if k.startswith("critic_products_fraction/"))
        return (f"{row['gflop_per_s']:.1f} GFLOP/s bare; critic step's fraction: {fractions} "
                f"(its products alone: {products})")
    if name.startswith("critic_kernels/"):
        slow = min(row["slowest_shapes"], key=lambda s: s["fraction_of_peak"])
        return (f"products {100 * row['share']['products']:.0f}% of the step at "
                f"{row['products_fraction_of_peak']:.2f} of peak, LSTM "
                f"{100 * row['share']['lstm']:.0f}% at {row['lstm_fraction_of_peak']:.2f}, rest "
                f"{100 * row['share']['rest']:.0f}%; ceiling {row['ceiling']:.2f}; slowest "
                f"{slow['op']} {'x'.join(map(str, slow['shapes'][-2]))}·"
                f"{'x'.join(map(str, slow['shapes'][-1]))} at {slow['fraction_of_peak']:.2f}")
    if name.startswith("critic_fixed_cost/") and "fixed_ms_for_bound" in row:
        return (f"per transition {row['ratio']:.2f}x (slopes {row['slope_ratio']:.2f}x); "
                f"fixed {row['fixed_ms']:.1f} ms, {row['bound']:g}x needs <= "
                f"{row['fixed_ms_for_bound']:.1f} ms")
    if name.startswith("critic_fixed_cost/") and "fixed_share_at_preset" in row:
        return (f"{row['fixed_ms']:.1f} ms fixed + {row['per_transition_us']:.1f} us/transition "
                f"(rms residual {row['residual_ms']:.1f} ms; batches {row['batches']}): fixed "
                f"{100 * row['fixed_share_at_preset']:.0f}% of a {max(row['batches'])}-"
                "transition step")
    if name.startswith("critic_fixed_cost/"):
        return (f"{row['fixed_ms']:.1f} ms fixed + {row['per_transition_us']:.1f} us/transition "
                f"(rms residual {row['residual_ms']:.1f} ms; horizons {row['horizons']})")
    if name.startswith("device/compare/"):
        return (f"{row['device']} vs {row['reference']}: max relative error "
                f"{row['max_relative_error']:.1e} ({row['worst']})")
    if name.startswith("device/") and "speedup" in row:
        return ", ".join(f"{k} {v:.1f}" for k, v in row.items() if k.endswith(("_s", "speedup")))
    if name == "device/smoke":
        return ", ".join(f"{k} {v['status']}/{v['resumed_status']}" for k, v in row.items()
                         if isinstance(v, dict))
    return ""


def critic_cost_rows(steps: int, benchmarks=("cheetah_dir", "ant_dir"), preset: str = "quick",
                     strong: str | None = "strong", **sizes) -> list[dict]:
    """Rows 8 (the module docstring): per benchmark the quick critic step's kernels and its
    fixed-cost fit, then the second benchmark's per-transition cost over the first's, then
    (``strong``) the fixed-cost fit of that preset's critic step on independent transitions."""
    from kshot_paper import critic_cost
    from kshot_paper.trainer import KShotTrainer

    rows, fits = [], {}
    for benchmark in benchmarks:
        trainer = KShotTrainer(trainer_config(benchmark, preset, **sizes))
        trainer.iterate()
        rows.append(critic_cost.kernels_row(trainer, benchmark, steps))
        fits[benchmark] = critic_cost.fixed_cost_row(benchmark, steps, preset, **sizes)
        rows.append(fits[benchmark])
    first = benchmarks[0]
    rows += [critic_cost.fixed_cost_verdict(fits, first, b) for b in benchmarks[1:]]
    if strong is not None:
        rows += [critic_cost.transition_fixed_cost_row(b, strong, 2 * steps, **sizes)
                 for b in benchmarks]
    return rows


def machine() -> dict:
    return {"python": platform.python_version(), "torch": torch.__version__,
            "cpu": platform.processor() or platform.machine(), "cores": os.cpu_count(),
            "torch_threads": torch.get_num_threads(), "load_average": list(os.getloadavg()),
            "cuda": torch.cuda.get_device_name() if torch.cuda.is_available() else None,
            "time": time.strftime("%Y-%m-%d %H:%M:%S")}


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default=None,
                        help="where to write the JSON (runs/bench.json; runs/bench-<device>.json "
                             "with --device)")
    parser.add_argument("--quick", action="store_true", help="fewer repeats (noisier)")
    parser.add_argument("--device", default=None,
                        help="instead of the table: the device check against the CPU (cuda)")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)  # as the trainer runs (torch_threads = 1)
    repeats = 2 if args.quick else 7
    start = time.perf_counter()
    rows = []
    print(f"{'row':<26} {'result':<100} target", flush=True)

    def add(row):
        rows.append(row)
        print(f"{row['row']:<26} {summary(row):<100} {verdict(row)}", flush=True)

    if args.device is not None:
        for row in device_rows(args.device):
            add(row)
    else:
        for benchmark in ("cheetah_vel", "nav2d", "ant_dir"):
            add(sampling_row(benchmark, 2 if args.quick else 5))
        add(meta_gradient_row(repeats))
        for row in trainer_rows(1 if args.quick else 2, repeats):
            add(row)
        for preset in ("long", "strong"):
            for benchmark in ("cheetah_dir", "ant_dir"):
                add(updates_row(benchmark, preset, 24 if args.quick else 96))
        for row in critic_cost_rows(4 if args.quick else 12):
            add(row)
    result = {"machine": machine(), "quick": args.quick, "device": args.device,
              "seconds": time.perf_counter() - start, "rows": rows,
              "targets": {name: verdict(r) for r in rows if (name := r["row"]) in TARGETS}}
    default = "runs/bench.json" if args.device is None else f"runs/bench-{args.device}.json"
    out = Path(args.out or default)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"({result['seconds']:.0f} s; load average {result['machine']['load_average']}; "
          f"written to {out})")
    return result


if __name__ == "__main__":
    main()
