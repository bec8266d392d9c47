"""How close sampling and meta-updates run to the physics limit: one table, one process.

    python -m kshot_paper.bench [--quick] [--out runs/bench.json]      (``make bench``)

Every row is measured in this process (the peak-memory row in a child process), as the median
of several repeats, in CPU seconds of the process (``time.process_time``; wall-clock figures go
into the JSON too): on a machine that other jobs share, wall time measures the others as well.
Each ratio row times its numerator and its denominator alternately within a repeat and reports
the median of the per-repeat ratios, so that slow drifts in the load cancel. The rows:

1. ``sampling/<benchmark>``: environment steps per second of the trial-phase sampler
   (:func:`~kshot_paper.sampler.run_phase` over N = 20 tasks in lockstep, K trial episodes of
   H steps, the LSTM context and the policy computed for all tasks every step, networks of the
   benchmark's ``quick`` preset), divided by the bare environment's ``env.step`` rate with
   precomputed actions (gymnasium's HalfCheetah-v5 and Ant-v5 for the MuJoCo benchmarks, our own
   Navigation2D for nav2d). 1.0 would mean the sampler costs nothing beyond the physics.
2. ``meta_gradient``: one meta-gradient for N = 20 tasks — θ'_i = U(θ, D_i) by eq. (17) on the
   K·H = 400 trial states of each task, the critic outer objective on the H = 200 test states,
   ``backward()`` to θ — divided by one first-order policy gradient (∇_θ of eq. (17)'s soft value
   at θ) on the same 20 × 400 trial states. The plain per-task loop
   (:func:`~kshot_paper.adaptation.adapt_tasks_reference`) is timed alongside.
3. ``critic_update``: one L^Q + L^V step (eqs. 9-10) of a ``cheetah_vel quick`` trainer, the
   contexts recomputed by the encoder over the sampled sequences: time per sequence and per
   transition.
4. ``memory``: peak resident memory of ``python -m kshot_paper.train with cheetah_vel quick``
   for a few iterations (a child process, its own ``ru_maxrss``), and the replay buffer's bytes
   per million stored transitions.
5. ``end_to_end``: iterations and environment steps per second of ``cheetah_vel quick``
   (:meth:`~kshot_paper.trainer.KShotTrainer.iterate`, evaluation not included).

``--quick`` runs fewer repeats and iterations (a check that the table builds, numbers noisier).
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

import kshot_paper  # noqa: F401  (registers the benchmarks)
from kshot_paper import adaptation
from kshot_paper.config import PAPER_TRIALS, PRESETS
from kshot_paper.envs.tasks import BENCHMARKS, make_env, meta_split
from kshot_paper.envs.throughput import BASE_ENVS
from kshot_paper.networks import ContextEncoder, QNetwork, SquashedGaussianPolicy
from kshot_paper.sampler import EncoderContext, run_phase

N_TASKS = 20  # tasks per sampler phase and per meta-gradient
TARGETS = {  # row -> (key, comparison, bound), the targets
    "sampling/cheetah_vel": ("ratio", ">=", 0.8),
    "meta_gradient": ("ratio", "<=", 3.0),
    "memory": ("peak_rss_gib", "<=", 2.0),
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
        with Stopwatch() as watch:
            phase, _, _ = run_phase(envs, policy, source, state, context, trials, horizon,
                                    seeds, tasks, noise)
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
    with Stopwatch() as total:
        phase, _, _ = run_phase(timed_envs, act, source, state, context, trials, horizon, seeds,
                                tasks, noise)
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
            params = adapt_fn(policy, q_net, obs, ctx, eps, inner_lr, alpha_temp, mask=mask)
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


def quick_config(**updates) -> dict:
    """The resolved sacred config of ``cheetah_vel quick`` (with ``updates``)."""
    from kshot_paper.config import ex

    with contextlib.redirect_stdout(io.StringIO()):
        run = ex.run("print_config", named_configs=["cheetah_vel", "quick"],
                     config_updates={"progress": False, **updates},
                     options={"--loglevel": "ERROR"})
    return dict(run.config)


def trainer_rows(iterations: int, critic_repeats: int) -> list[dict]:
    """End to end (``iterate``) and the critic update of a ``cheetah_vel quick`` trainer."""
    from kshot_paper.trainer import KShotTrainer

    cfg = quick_config()
    threads = torch.get_num_threads()
    trainer = KShotTrainer(cfg)
    trainer.iterate()  # warm-up; fills the replay buffer with the first sequences
    cpu, wall, steps = [], [], []
    for _ in range(iterations):
        before = trainer.env_steps
        watch = timed(trainer.iterate)
        cpu.append(watch.cpu)
        wall.append(watch.wall)
        steps.append(trainer.env_steps - before)
    per_it = median(cpu)

    def critic_step():
        if hasattr(trainer, "replay_batch"):  # the batch is drawn by the caller
            trainer.critic_update(*trainer.replay_batch())
        else:
            trainer.critic_update()

    critic_step()
    critic = median(timed(critic_step).cpu for _ in range(critic_repeats))
    seq_len = trainer.replay.max_len
    transitions = float(trainer.replay.lengths[: len(trainer.replay)].mean())
    batch = cfg["batch_sequences"]
    torch.set_num_threads(threads)  # the trainer sets its own thread count
    return [
        {"row": "critic_update", "batch_sequences": batch, "sequence_length": seq_len,
         "step_s": critic, "per_sequence_ms": 1e3 * critic / batch,
         "per_transition_us": 1e6 * critic / (batch * transitions),
         "critic_updates_per_iteration": cfg["critic_updates"], "repeats": critic_repeats},
        {"row": "end_to_end", "config": "cheetah_vel quick", "n_tasks": cfg["n_tasks"],
         "iterations_timed": iterations, "iteration_s": per_it,
         "iterations_per_s": 1.0 / per_it, "env_steps_per_s": median(steps) / per_it,
         "iteration_wall_s": median(wall), "torch_threads": cfg["torch_threads"]},
    ]


def memory_row(iterations: int) -> dict:
    """Peak RSS of a short ``cheetah_vel quick`` training run, and replay bytes/transition."""
    from kshot_paper.replay import SequenceReplay

    cfg = quick_config()
    env = make_env("cheetah_vel")
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    seq_len = (cfg["trials"] + 1) * cfg["horizon"]
    replay = SequenceReplay(16, seq_len, obs_dim, act_dim, env.unwrapped.task_feature_dim)
    bytes_per_million = replay.nbytes() / (16 * seq_len) * 1e6
    with tempfile.TemporaryDirectory() as tmp:
        argv = [sys.executable, "-m", "kshot_paper.train", "-l", "ERROR", "-F", tmp, "with",
                "cheetah_vel", "quick", f"n_iterations={iterations}", "progress=False",
                f"eval_every={iterations}", f"checkpoint_every={iterations}"]
        log = Path(tmp) / "stderr.txt"
        start = time.perf_counter()
        with open(log, "wb") as err:
            proc = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=err)
            _, status, usage = os.wait4(proc.pid, 0)  # the child's own rusage
        elapsed = time.perf_counter() - start
        proc.returncode = os.waitstatus_to_exitcode(status)
        if proc.returncode != 0:
            raise RuntimeError(f"{' '.join(argv)} failed ({proc.returncode}):\n"
                               f"{log.read_text(errors='replace')[-2000:]}")
    peak = usage.ru_maxrss * 1024  # kilobytes on Linux
    child_cpu = usage.ru_utime + usage.ru_stime
    full = SequenceReplay(cfg["replay_capacity"], seq_len, obs_dim, act_dim, 1).nbytes()
    return {"row": "memory", "config": f"cheetah_vel quick n_iterations={iterations}",
            "peak_rss_gib": peak / 2**30, "run_wall_s": elapsed, "run_cpu_s": child_cpu,
            "replay_bytes_per_million_transitions": bytes_per_million,
            "replay_full_capacity_mib": full / 2**20}


# --------------------------------------------------------------------------- the table


def verdict(row: dict) -> str:
    target = TARGETS.get(row["row"])
    if target is None:
        return ""
    key, op, bound = target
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
    if name == "critic_update":
        return (f"{1e3 * row['step_s']:.1f} ms per step of {row['batch_sequences']} sequences: "
                f"{row['per_sequence_ms']:.2f} ms/sequence, "
                f"{row['per_transition_us']:.2f} us/transition")
    if name == "memory":
        return (f"peak RSS {row['peak_rss_gib']:.2f} GiB; replay "
                f"{row['replay_bytes_per_million_transitions'] / 2**20:.0f} MiB per 1e6 "
                "transitions")
    if name == "end_to_end":
        return (f"{row['iterations_per_s']:.3f} it/s ({row['iteration_s']:.2f} s/it), "
                f"{row['env_steps_per_s']:,.0f} env steps/s")
    return ""


def machine() -> dict:
    return {"python": platform.python_version(), "torch": torch.__version__,
            "cpu": platform.processor() or platform.machine(), "cores": os.cpu_count(),
            "torch_threads": torch.get_num_threads(), "load_average": list(os.getloadavg()),
            "time": time.strftime("%Y-%m-%d %H:%M:%S")}


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="runs/bench.json", help="where to write the JSON")
    parser.add_argument("--quick", action="store_true", help="fewer repeats (noisier)")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)  # as the trainer runs (torch_threads = 1)
    repeats = 2 if args.quick else 7
    start = time.perf_counter()
    rows = []
    print(f"{'row':<21} {'result':<104} target", flush=True)

    def add(row):
        rows.append(row)
        print(f"{row['row']:<21} {summary(row):<104} {verdict(row)}", flush=True)

    for benchmark in ("cheetah_vel", "nav2d", "ant_dir"):
        add(sampling_row(benchmark, 2 if args.quick else 5))
    add(meta_gradient_row(repeats))
    critic, end_to_end = trainer_rows(1 if args.quick else 3, repeats)
    add(critic)
    add(memory_row(2 if args.quick else 3))
    add(end_to_end)
    result = {"machine": machine(), "quick": args.quick,
              "seconds": time.perf_counter() - start, "rows": rows,
              "targets": {name: verdict(r) for r in rows if (name := r["row"]) in TARGETS}}
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"({result['seconds']:.0f} s; load average {result['machine']['load_average']}; "
          f"written to {out})")
    return result


if __name__ == "__main__":
    main()
