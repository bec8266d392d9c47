"""The learner check: this package's SAC learner beside a maintained SAC, both told the task.

The reference is stable-baselines3's SAC (or sb3-contrib's CrossQ) with its published defaults
(one gradient step of 256 independent transitions per env step, 2 × 256 networks, α tuned), on
the package's own environments with the task's feature vector appended to the observation, as
the ``oracle`` reference sees it. Each training episode draws its task uniformly from the
benchmark's meta-training tasks. Evaluations are made as the trainer makes them: every
``eval_every`` env steps, ``n_eval_tasks`` deterministic test episodes cycling over the
meta-test tasks, each reset seeded from the run's own generator; ``test/return`` is their mean
raw return, logged against env steps.

stable-baselines3 is a yardstick here, not the package's learner: it is imported only by this
module, whose runs are kept under ``records/probes/learner/``. Command line::

    python -m kshot_paper.learner_check reference --benchmark cheetah_dir --seeds 2
    python -m kshot_paper.learner_check table      # the probe ladder, from the records
    python -m kshot_paper.learner_check figure     # its curves, figures/learner_check.png
"""

from __future__ import annotations

import argparse
import json
import sys
import textwrap
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
from sacred import Experiment
from sacred.observers import FileStorageObserver

from kshot_paper.budgets import PEARL_LOGS, pearl_logs_band
from kshot_paper.envs.tasks import make_env, meta_split
from kshot_paper.rules import ADAPTATIONS

PROBES = Path("records") / "probes" / "learner"
ALGOS = ("sac", "crossq")
MUJOCO = ("cheetah_dir", "cheetah_vel", "ant_dir")


class TaskInObservation(gym.Wrapper):
    """A task environment whose observation ends with the task's features.

    Every reset without a task draws one uniformly from ``tasks`` with the wrapper's own
    generator (seeded by the first seeded reset); ``reset(options={"task": t})`` sets ``t``.
    """

    def __init__(self, env: gym.Env, tasks: list[dict]):
        super().__init__(env)
        if not tasks:
            raise ValueError("TaskInObservation needs at least one task to draw from")
        self.tasks = list(tasks)
        self._features = {i: env.unwrapped.task_features(t) for i, t in enumerate(self.tasks)}
        self._now = np.zeros(env.unwrapped.task_feature_dim, np.float32)
        inner = env.observation_space
        k = len(self._now)
        self.observation_space = gym.spaces.Box(
            np.concatenate([inner.low, np.full(k, -np.inf)]).astype(np.float32),
            np.concatenate([inner.high, np.full(k, np.inf)]).astype(np.float32),
            dtype=np.float32)
        self._rng = np.random.default_rng(0)

    def _obs(self, obs) -> np.ndarray:
        return np.concatenate([np.asarray(obs, np.float32), self._now])

    def reset(self, *, seed=None, options=None):
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        options = dict(options or {})
        task = options.pop("task", None)
        if task is None:
            task = self.tasks[int(self._rng.integers(len(self.tasks)))]
        self._now = self.env.unwrapped.task_features(task)
        obs, info = self.env.reset(seed=seed, options={**options, "task": task})
        return self._obs(obs), info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        return self._obs(obs), reward, terminated, truncated, info


def evaluate(predict, env: TaskInObservation, tasks: list[dict], n: int,
             rng: np.random.Generator) -> float:
    """Mean raw return of ``n`` deterministic episodes, task ``i`` = ``tasks[i % len]``, each
    reset seeded from ``rng`` (the trainer's evaluation: one test episode per task slot)."""
    returns = []
    for i in range(n):
        obs, _ = env.reset(seed=int(rng.integers(0, 2**31 - 1)),
                           options={"task": tasks[i % len(tasks)]})
        total, done = 0.0, False
        while not done:
            obs, r, term, trunc, _ = env.step(predict(obs))
            total += float(r)
            done = term or trunc
        returns.append(total)
    return float(np.mean(returns))


ex = Experiment("learner_check", save_git_info=False)


@ex.config
def reference_config():
    benchmark = "cheetah_dir"  # cheetah_dir | cheetah_vel | ant_dir
    algo = "sac"  # sac: stable-baselines3's SAC | crossq: sb3-contrib's CrossQ
    seed = 1  # seeds the library, the task draws and the evaluation resets
    env_steps = 100_000  # training env steps (one gradient step each, the library default)
    eval_every = 12_000  # env steps between evaluations (the long preset's: 10 × 1,200)
    n_eval_tasks = 6  # deterministic test episodes per evaluation (the long preset's)
    torch_threads = 1  # intra-op threads (two runs side by side fill a 2-core machine)


def check_reference_config(cfg: dict) -> None:
    """A clear error before any work for a value the reference does not take."""
    if cfg["benchmark"] not in MUJOCO:
        raise ValueError(f"benchmark={cfg['benchmark']!r} is not allowed; choose one of "
                         f"{list(MUJOCO)}")
    if cfg["algo"] not in ALGOS:
        raise ValueError(f"algo={cfg['algo']!r} is not allowed; choose one of {list(ALGOS)}")
    for key in ("env_steps", "eval_every", "n_eval_tasks", "torch_threads"):
        v = cfg[key]
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise ValueError(f"{key}={v!r} is not allowed; it must be an integer >= 1")
    seed = cfg["seed"]
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed < 2**31:
        raise ValueError(f"seed={seed!r} is not allowed; it must be an integer in [0, 2**31)")


def build_model(algo: str, env: gym.Env, seed: int):
    """The library's algorithm with its published defaults (only the seed and device set)."""
    if algo == "crossq":
        from sb3_contrib import CrossQ

        return CrossQ("MlpPolicy", env, seed=seed, device="cpu", verbose=0)
    from stable_baselines3 import SAC

    return SAC("MlpPolicy", env, seed=seed, device="cpu", verbose=0)


def train_reference(cfg: dict, run) -> float:
    """Train the reference as ``cfg`` says, logging ``test/return`` against env steps."""
    import stable_baselines3
    import torch
    from stable_baselines3.common.callbacks import BaseCallback

    from kshot_paper.train import code_version

    check_reference_config(cfg)
    torch.set_num_threads(cfg["torch_threads"])
    train_tasks, test_tasks = meta_split(cfg["benchmark"])
    env = TaskInObservation(make_env(cfg["benchmark"], disable_env_checker=True), train_tasks)
    env.reset(seed=cfg["seed"])
    eval_env = TaskInObservation(make_env(cfg["benchmark"], disable_env_checker=True),
                                 test_tasks)
    eval_rng = np.random.default_rng(cfg["seed"] + 1_000_003)
    model = build_model(cfg["algo"], env, cfg["seed"])
    run.info.update(code=code_version(), torch=str(torch.__version__),
                    library=f"stable-baselines3 {stable_baselines3.__version__}")
    t0, c0 = time.time(), time.process_time()
    last = {}

    def predict(obs):
        return model.predict(obs, deterministic=True)[0]

    def log_eval(step: int) -> None:
        ret = evaluate(predict, eval_env, test_tasks, cfg["n_eval_tasks"], eval_rng)
        last.update({"test/return": ret})
        run.log_scalar("test/return", ret, step)
        run.log_scalar("time/cpu_s", time.process_time() - c0, step)
        print(f"{cfg['benchmark']} {cfg['algo']} seed {cfg['seed']}: {step} env steps, "
              f"test return {ret:.1f}, {(time.time() - t0) / 60:.1f} min", flush=True)

    class EvalEvery(BaseCallback):
        def _on_step(self) -> bool:
            if self.num_timesteps % cfg["eval_every"] == 0:
                log_eval(self.num_timesteps)
            return True

    model.learn(total_timesteps=cfg["env_steps"], callback=EvalEvery())
    if model.num_timesteps % cfg["eval_every"]:
        log_eval(model.num_timesteps)
    run.info.update(final_eval=dict(last), env_steps=int(model.num_timesteps),
                    cpu_minutes=(time.process_time() - c0) / 60,
                    wall_minutes=(time.time() - t0) / 60)
    return last["test/return"]


@ex.main
def _reference_main(_config, _run):
    return train_reference(dict(_config), _run)


def reference_name(algo: str, seed: int) -> str:
    return f"sb3_{algo}_seed{seed}"


def run_references(benchmark: str, seeds, algo: str = "sac", store: Path | None = None,
                   publish_dir: Path | None = None, env_steps: int = 100_000) -> list[Path]:
    """Train the reference for each of ``seeds`` (an int n: seeds 1..n) unless a COMPLETED
    record of it is already in ``publish_dir``; each completed run is published there at once.
    Returns the records."""
    from kshot_paper.records import load_record, publish

    store = Path(store or Path("runs") / "probes" / "learner" / benchmark)
    publish_dir = Path(publish_dir or PROBES / benchmark)
    check_reference_config({"benchmark": benchmark, "algo": algo, "env_steps": env_steps,
                            "eval_every": 1, "n_eval_tasks": 1, "torch_threads": 1, "seed": 1})
    done = []
    for seed in (range(1, seeds + 1) if isinstance(seeds, int) else seeds):
        dest = publish_dir / reference_name(algo, seed)
        if (dest / "run.json").exists() and load_record(dest).status == "COMPLETED":
            print(f"{dest}: COMPLETED record committed, skipped")
            done.append(dest)
            continue
        obs = FileStorageObserver(str(store))
        ex.observers[:] = [obs]
        r = ex.run(config_updates={"benchmark": benchmark, "algo": algo, "seed": seed,
                                   "env_steps": env_steps},
                   options={"--capture": "sys"})
        if r.status != "COMPLETED":
            raise RuntimeError(f"{benchmark} {algo} seed {seed} ended {r.status}")
        done.append(publish(Path(obs.dir), dest, trajectories=False))
        print(f"published {dest}")
    return done


# -- the probe ladder: its table and figure, from the records ---------------------------------

LADDER_BUDGETS = (50_000, 100_000, 200_000)
#: config keys that say where and how a run ran, not what it learned with
_NOT_LEARNING = {"seed", "max_env_steps", "n_iterations", "progress", "checkpoint_dir",
                 "resume", "device", "torch_threads", "preset"}
_SHORT = {"batch_transitions": "{} independent transitions",
          "critic_updates": "{} critic steps/it", "replay_meta_updates": "{} θ steps/it",
          "hidden": "hidden {}", "critic_layer_norm": "LayerNorm {}",
          "critic_dropout": "dropout {}", "target_entropy": "α tuned (target {}/dim)",
          "policy_lr": "θ lr {}", "critic_lr": "critic lr {}", "encoder_lr": "φ lr {}",
          "encoder_every": "encode every {} steps", "batch_sequences": "{} sequences",
          "inner_lr": "step size β = {}"}
#: the config keys of adaptation step sizes (eq. 5's β, eq. (12)'s own)
_STEP_SIZES = {"inner_lr", *(a.step_size_key for a in ADAPTATIONS.values() if a.step_size_key)}


def pearl_mean(benchmark: str, budget: float, path: Path = PEARL_LOGS) -> tuple[float, int]:
    """PEARL's own 5-seed mean at ``budget`` env steps (each seed's log interpolated), and n."""
    import pandas as pd

    from kshot_paper.budgets import at_steps

    df = pd.read_csv(path)
    df = df[(df.method == "pearl") & (df.benchmark == benchmark)]
    vals = [at_steps(g.env_steps, g["return"], budget)
            for _, g in df.sort_values("env_steps").groupby("run")]
    vals = [v for v in vals if np.isfinite(v)]
    return (float(np.mean(vals)) if vals else float("nan")), len(vals)


def rung_key(rec, base: dict) -> tuple:
    """What a learner run changes from ``base`` (the long preset's config of its method), as
    sorted ``(key, value)`` pairs, step sizes only for a run that takes an adaptation step; a
    reference run is ``(("reference", algo),)``."""
    cfg = rec.config
    if "algo" in cfg:
        return (("reference", cfg["algo"]),)
    from kshot_paper.records import takes_a_step

    # a step size is part of what a run learns only where the run takes an adaptation step
    skip = _NOT_LEARNING | (set() if takes_a_step(cfg) else _STEP_SIZES)
    diff = [(k, tuple(v) if isinstance(v, list) else v) for k, v in sorted(cfg.items())
            if k not in skip and base.get(k) != v]
    return tuple(diff)


def strong_key(benchmark: str = "cheetah_dir", steps: bool = False) -> tuple:
    """The rung key of the strong preset: what it changes from the long one (its schedule,
    and with ``steps``, for a method that takes an adaptation step, its step sizes too)."""
    from kshot_paper.config import PRESETS

    long, strong = PRESETS[benchmark]["long"], PRESETS[benchmark]["strong"]
    return tuple(sorted((k, v) for k, v in strong.items()
                        if long.get(k) != v and (steps or k not in _STEP_SIZES)))


def rung_label(key: tuple, steps: bool = False) -> str:
    """A rung's name; ``steps``: the rung's runs take an adaptation step, so a strong
    schedule at another step size than the strong preset's is named with its step size."""
    from kshot_paper.config import PRESETS

    if set(key) == set(strong_key(steps=steps)):
        return ("strong preset (256 independent transitions, 1200 critic steps/it, 100 θ "
                "steps/it, encode every 12 steps)")
    if key and key[0][0] == "reference":
        return {"sac": "stable-baselines3 SAC (defaults)",
                "crossq": "sb3-contrib CrossQ (defaults)"}[key[0][1]]
    if not key:
        return "long preset (2 whole sequences, 1/12)"
    def word(k, v):
        if isinstance(v, float):
            v = f"{v:g}".replace("-", "−")
        v = "×".join(map(str, v)) if isinstance(v, tuple) else v
        return _SHORT.get(k, k + " {}").format(v).replace("LayerNorm True", "LayerNorm")

    schedule, strong = set(strong_key()), set(strong_key(steps=steps))
    if schedule <= set(key):  # the strong schedule and something else: named as such
        extra = [(k, v) for k, v in key if (k, v) not in strong]
        if steps and not any(k in _STEP_SIZES for k, _ in key) and strong != schedule:
            # at long's step size, which the key leaves out (it is the base's)
            extra.append(("inner_lr", PRESETS["cheetah_dir"]["long"]["inner_lr"]))
        return "strong preset, " + ", ".join(word(k, v) for k, v in extra)
    return ", ".join(word(k, v) for k, v in key)


def _per_100k(rec) -> tuple[float, str]:
    """Minutes per 100 k env steps: CPU minutes where the record has them, else wall."""
    from datetime import datetime

    steps = rec.info.get("env_steps") or float("nan")
    if "cpu_minutes" in rec.info:
        resumed = rec.info.get("resumed_from") or {}
        if resumed:  # the CPU time is the resuming process's: count only its env steps
            cfg = rec.config
            steps -= resumed["iteration"] * cfg["n_tasks"] * (cfg["trials"] + 1) * cfg["horizon"]
        return rec.info["cpu_minutes"] * 1e5 / steps, "cpu"
    run = json.loads((rec.path / "run.json").read_text())
    wall = (datetime.fromisoformat(run["stop_time"])
            - datetime.fromisoformat(run["start_time"])).total_seconds() / 60
    return wall * 1e5 / steps, "wall"


def _env_steps_per_iteration(rec) -> float:
    """The env steps an iteration of ``rec`` made, on average over the run (on Ant, episodes
    that end early make iterations shorter than n_tasks · (K + 1) · H); that nominal number
    for a record that does not say."""
    cfg = rec.config
    nominal = cfg.get("n_tasks", 1) * (cfg.get("trials", 0) + 1) * cfg.get("horizon", 1)
    iterations = len(rec.metric("loss/q"))  # logged once an iteration
    steps = rec.info.get("env_steps")
    return steps / iterations if iterations and steps else float(nominal)


def ladder(benchmark: str, probes: Path = PROBES, long_records: Path = Path("records/long"),
           method: str = "oracle"):
    """One row per rung of ``benchmark``'s learner ladder: the long preset's own ``method``
    runs (their first 100 k env steps), every probe under ``probes/<benchmark>`` and the
    references; returns at the ladder's budgets (mean over seeds, per seed), cost, and the
    rung's gradient steps per env step and transitions per step."""
    import pandas as pd

    from kshot_paper.budgets import at_steps
    from kshot_paper.records import load_records, takes_a_step, unique_configs

    base = _base_config(benchmark, "kshot" if method == "none" else method,
                        "reparam" if method == "kshot" else "none")
    match = {"method": "oracle" if method == "oracle" else "kshot"}
    recs = [r for r in load_records(Path(long_records) / benchmark, **match)
            if r.config.get("adaptation") == base["adaptation"]]
    recs += [r for r in load_records(Path(probes) / benchmark)
             if "algo" in r.config or (r.config.get("method") == match["method"]
                                       and r.config.get("adaptation") == base["adaptation"])]
    groups: dict[tuple, list] = {}
    for rec in unique_configs(recs):
        groups.setdefault(rung_key(rec, base), []).append(rec)
    rows = []
    for key, rs in groups.items():
        cfg = rs[0].config
        per_step = np.mean([_env_steps_per_iteration(r) for r in rs])
        row = {"rung": rung_label(key, steps=takes_a_step(cfg)), "seeds": len(rs)}
        for b in LADDER_BUDGETS:
            vals = [at_steps(r.metric("test/return").step, r.metric("test/return").value, b)
                    for r in rs]
            row[f"{b // 1000} k"] = float(np.mean(vals))
            row[f"{b // 1000} k per seed"] = vals
        costs = [_per_100k(r) for r in rs]
        row["min per 100 k"] = float(np.mean([c for c, _ in costs]))
        row["clock"] = "/".join(sorted({k for _, k in costs}))
        if "algo" in cfg:
            row["steps per env step"], row["transitions per step"] = 1.0, 256
        else:
            row["steps per env step"] = cfg["critic_updates"] / per_step
            seq_len = (cfg["trials"] + 1) * cfg["horizon"]
            row["transitions per step"] = (cfg.get("batch_transitions") or
                                           cfg["batch_sequences"] * seq_len)
        rows.append(row)
    df = pd.DataFrame(rows)
    return df.sort_values("100 k").reset_index(drop=True) if len(df) else df


def _num(v: float) -> str:
    return f"{v:.0f}".replace("-", "−") if np.isfinite(v) else "—"


def ladder_markdown(benchmark: str, **kw) -> str:
    """The ladder as the docs' markdown table, PEARL's own 5-seed mean as its last row."""
    df = ladder(benchmark, **kw)
    lines = ["| rung | seeds | 50 k | 100 k (per seed) | 200 k (per seed) | gradient steps per "
             "env step | transitions per gradient step | minutes per 100 k env steps |",
             "| --- | --- | --- | --- | --- | --- | --- | --- |"]

    def with_seeds(r, budget: str) -> str:
        if not np.isfinite(r[budget]):
            return "—"
        return f"{_num(r[budget])} ({', '.join(_num(v) for v in r[budget + ' per seed'])})"

    for r in df.to_dict("records"):
        lines.append(f"| {r['rung']} | {r['seeds']} | {_num(r['50 k'])} | "
                     f"{with_seeds(r, '100 k')} | {with_seeds(r, '200 k')} | "
                     f"{r['steps per env step']:.3g} | {r['transitions per step']} | "
                     f"{r['min per 100 k']:.1f} ({r['clock']}) |")
    (p50, n), (p100, _), (p200, _) = (pearl_mean(benchmark, b) for b in LADDER_BUDGETS)
    lines.append(f"| PEARL's own logs (infers the task) | {n} | {_num(p50)} | {_num(p100)} | "
                 f"{_num(p200)} | | | |")
    return "\n".join(lines)


def update_docs(path: Path = Path("docs/learner.md"), benchmark: str = "cheetah_dir",
                **kw) -> list[str]:
    """Rewrite the ladder tables of ``path`` from the records: the text between
    ``<!-- ladder:METHOD -->`` and ``<!-- /ladder:METHOD -->`` becomes
    ``ladder_markdown(benchmark, method=METHOD)``, and between ``<!-- ladder:BENCH/METHOD -->``
    and its end mark, BENCH's table. Returns the marks whose table changed."""
    text = Path(path).read_text()
    changed = []
    marks = [(m, benchmark, m) for m in ("oracle", "kshot", "none")]
    marks += [(f"{b}/{m}", b, m) for b in MUJOCO for m in ("oracle", "kshot", "none")]
    for mark, bench, method in marks:
        start, end = f"<!-- ladder:{mark} -->\n", f"<!-- /ladder:{mark} -->"
        if start not in text:
            continue
        head, rest = text.split(start, 1)
        old, tail = rest.split(end, 1)
        old, end = old.removesuffix("\n"), "\n" + end  # an empty table: the marks adjoin
        new = ladder_markdown(bench, method=method, **kw)
        if new != old:
            changed.append(mark)
        text = head + start + new + end + tail
    Path(path).write_text(text)
    return changed


def _rung_curves(recs) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The k-th evaluations of the seeds at their mean env steps: x, mean, min, max."""
    series = [r.metric("test/return") for r in recs]
    k = min(len(m) for m in series)
    steps = np.mean([m.step.to_numpy()[:k] for m in series], axis=0)
    vals = np.array([m.value.to_numpy()[:k] for m in series])
    return steps, vals.mean(0), vals.min(0), vals.max(0)


#: the rungs the figure draws: the batch and the update ratio (the table has every rung)
FIGURE_KEYS = {"batch_transitions", "critic_updates", "replay_meta_updates"}


def _strong_and_critic_form(key: tuple, benchmark: str) -> bool:
    """The strong preset's rung, alone or with its critics' form changed (LayerNorm, DroQ's
    dropout): the rungs the figure draws beside the batch and ratio ones."""
    strong = set(strong_key(benchmark))
    return strong <= set(key) and {k for k, _ in set(key) - strong} <= {
        "critic_layer_norm", "critic_dropout"}


def ladder_figure(benchmarks=("cheetah_dir", "ant_dir"), probes: Path = PROBES,
                  long_records: Path = Path("records/long"), figures_dir="figures"):
    """``figures/learner_check.png``: per benchmark, the mean test return over its seeds of
    every rung that changes only the batch or the update ratio, and of the strong preset's
    oracle, alone or with its critics' form changed (band: the seeds' range, n in
    the legend), the reference dashed, PEARL's own 5-seed mean ± std as a grey band, over the
    first 100 k env steps."""
    import matplotlib.pyplot as plt

    from kshot_paper.plots import save
    from kshot_paper.records import load_records

    fig, axes = plt.subplots(1, len(benchmarks), figsize=(7.6 * len(benchmarks), 5.2),
                             squeeze=False)
    for ax, bench in zip(axes[0], benchmarks, strict=True):
        base = _base_config(bench, "oracle", "none")
        recs = [r for r in load_records(Path(long_records) / bench, method="oracle")]
        recs += [r for r in load_records(Path(probes) / bench)
                 if "algo" in r.config or r.config.get("method") == "oracle"]
        groups: dict[tuple, list] = {}
        for rec in recs:
            key = rung_key(rec, base)
            if (key[:1] == (("reference", "sac"),) or {k for k, _ in key} <= FIGURE_KEYS
                    or _strong_and_critic_form(key, bench)):
                groups.setdefault(key, []).append(rec)
        # tab10 without its grey, which is PEARL's
        colours = iter(c for i, c in enumerate(plt.get_cmap("tab10").colors) if i != 7)
        for key in sorted(groups, key=lambda k: (k[:1] == (("reference", "sac"),), k)):
            x, mean, lo, hi = _rung_curves(groups[key])
            keep = x <= 101_000
            ref = key and key[0][0] == "reference"
            colour = "black" if ref else next(colours)
            ax.plot(x[keep], mean[keep], "--" if ref else "-", color=colour, marker="o",
                    markersize=3,
                    label=textwrap.fill(f"{rung_label(key)} (n = {len(groups[key])})", 64))
            if len(groups[key]) > 1:
                ax.fill_between(x[keep], lo[keep], hi[keep], color=colour, alpha=0.12)
        grid, m, sd, n = pearl_logs_band(bench, path=PEARL_LOGS)
        ax.plot(grid, m, color="grey", lw=2, label=f"PEARL's own logs, infers the task "
                f"(mean ± std, n = {n})")
        ax.fill_between(grid, m - sd, m + sd, color="grey", alpha=0.2)
        ax.set_title(f"{bench}: learners told the task")
        ax.set_xlabel("environment steps")
        ax.set_ylabel("test return (6 deterministic episodes)")
        ax.set_xlim(0, 102_000)
        ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.13), ncol=2,
                  frameon=False)  # below the axes: no curve hidden
    fig.tight_layout()
    paths = save(fig, "learner_check", figures_dir)
    plt.close(fig)
    return paths


def _base_config(benchmark: str, method: str, adaptation: str) -> dict:
    """The long preset's config of a learner: the base its rungs are keyed against."""
    from kshot_paper.config import resolved_config

    named = [benchmark, "long"] + ([method] if method in ("oracle", "random") else [])
    return resolved_config(named, {"adaptation": adaptation} if method == "kshot" else {})


def on_strong_schedule(rec, benchmark: str, bases: dict | None = None) -> bool:
    """Whether ``rec`` ran the strong preset's schedule and nothing else beside it (at any
    step size): its rung key, step sizes left out, is the strong preset's."""
    cfg = rec.config
    if "algo" in cfg:
        return False
    which = (benchmark, cfg.get("method", "kshot"), cfg.get("adaptation", "reparam"))
    bases = {} if bases is None else bases
    if which not in bases:
        bases[which] = _base_config(*which)
    key = {(k, v) for k, v in rung_key(rec, bases[which]) if k not in _STEP_SIZES}
    return key == set(strong_key(benchmark))


def behaviour_figure(probes: Path = PROBES, figures_dir="figures",
                     benchmarks=("cheetah_dir", "ant_dir")) -> list[Path]:
    """``figures/learner_check_behaviour_<benchmark>.png``: what the K trials and the test
    episode of the strong preset's learners do, per seed (rows: K-shot at each step size it
    was trained with, context only, then the oracle), from the records' ``behaviour.json``;
    for each of ``benchmarks`` that has such records."""
    import matplotlib.pyplot as plt

    from kshot_paper.plots import behaviour_figure as draw
    from kshot_paper.plots import save
    from kshot_paper.records import load_records, takes_a_step

    def order(rec):  # K-shot at each step size, then context only, then the oracle
        steps = takes_a_step(rec.config)
        return (not steps, rec.config["method"] == "oracle",
                -rec.config["inner_lr"] if steps else 0, rec.config["seed"])

    paths, bases = [], {}
    for benchmark in benchmarks:
        folder = Path(probes) / benchmark
        recs = [r for r in (load_records(folder) if folder.is_dir() else [])
                if "algo" not in r.config]  # the references keep no behaviour
        rows = {}
        for rec in sorted(recs, key=order):
            if rec.behaviour and on_strong_schedule(rec, benchmark, bases):
                what = ("oracle" if rec.config["method"] == "oracle"
                        else f"K-shot, β = {rec.config['inner_lr']:g}"
                        if takes_a_step(rec.config) else "context only")
                rows[f"{what}, seed {rec.config['seed']}"] = rec
        if rows:
            fig = draw(rows, benchmark, n_tasks=2)
            paths += save(fig, f"learner_check_behaviour_{benchmark}", figures_dir)
            plt.close(fig)
    if not paths:
        raise ValueError(f"no strong-preset record with behaviour.json under {probes} for "
                         f"{', '.join(benchmarks)}")
    return paths


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m kshot_paper.learner_check",
                                 description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="command", required=True)
    ref = sub.add_parser("reference", help="train the maintained SAC reference")
    ref.add_argument("--benchmark", required=True, choices=list(MUJOCO))
    ref.add_argument("--seeds", type=int, default=2, help="seeds 1..SEEDS (default 2)")
    ref.add_argument("--seed", type=int, action="append",
                     help="train only this seed (repeatable); overrides --seeds")
    ref.add_argument("--algo", default="sac", choices=list(ALGOS))
    ref.add_argument("--env-steps", type=int, default=100_000)
    ref.add_argument("--publish-dir", type=Path)
    tab = sub.add_parser("table", help="print the probe ladder's markdown table")
    tab.add_argument("--benchmark", default="cheetah_dir", choices=list(MUJOCO))
    tab.add_argument("--method", default="oracle", choices=["oracle", "kshot", "none"])
    doc = sub.add_parser("docs", help="rewrite the ladder tables of docs/learner.md from the "
                         "records")
    doc.add_argument("--file", type=Path, default=Path("docs/learner.md"))
    fig = sub.add_parser("figure", help="draw figures/learner_check.png and "
                         "learner_check_behaviour_<benchmark>.png from the records")
    fig.add_argument("--benchmarks", nargs="+", default=["cheetah_dir", "ant_dir"],
                     choices=list(MUJOCO))
    args = ap.parse_args(argv)
    if args.command == "table":
        print(ladder_markdown(args.benchmark, method=args.method))
    elif args.command == "docs":
        changed = update_docs(args.file)
        print(f"{args.file}: " + (f"rewrote the {', '.join(changed)} tables" if changed
                                  else "the tables already match the records"))
    elif args.command == "figure":
        print("\n".join(map(str, ladder_figure(tuple(args.benchmarks)) + behaviour_figure())))
    if args.command == "reference":
        run_references(args.benchmark, args.seed or args.seeds, args.algo,
                       publish_dir=args.publish_dir,
                       env_steps=args.env_steps)
    return 0


if __name__ == "__main__":
    sys.exit(main())
