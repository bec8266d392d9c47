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
import sys
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
from sacred import Experiment
from sacred.observers import FileStorageObserver

from kshot_paper.envs.tasks import make_env, meta_split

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
    run.info.update(code=code_version(), torch=torch.__version__,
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
    args = ap.parse_args(argv)
    if args.command == "reference":
        run_references(args.benchmark, args.seed or args.seeds, args.algo,
                       publish_dir=args.publish_dir,
                       env_steps=args.env_steps)
    return 0


if __name__ == "__main__":
    sys.exit(main())
