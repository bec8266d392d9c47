"""Command-line entry point: ``python -m kshot_paper.train with nav2d quick seed=1``.

Sacred's own command line, so ``print_config``, ``-F DIR`` and ``-m MONGO`` work as usual.
When no observer is named on the command line, runs are recorded by a FileStorageObserver into
``runs/`` (only here: tests and notebooks calling ``ex.run`` write nothing by surprise).

Resume a run (killed or finished early) with the same config plus ``resume=runs/<id>``: the new
run reloads the checkpoint, re-logs the metrics recorded so far and continues; its record ends
with the same metrics as an uninterrupted run of the same seed.
"""

from __future__ import annotations

import json
import sys
import tempfile
from pathlib import Path

from sacred.observers import FileStorageObserver
from tqdm.auto import tqdm

from kshot_paper.checkpoint import load_checkpoint, save_checkpoint
from kshot_paper.config import ex
from kshot_paper.trainer import KShotTrainer, validate_config

TRAJECTORY_ARTIFACT = "eval_trajectories.json"


class MetricLog:
    """Forwards scalars to sacred (step = environment steps so far) and keeps the history,
    which goes into every checkpoint so a resumed run can re-log it."""

    def __init__(self, run):
        self.run = run
        self.history: list[tuple[str, int, float]] = []

    def log(self, metrics: dict[str, float], step: int) -> None:
        for name, value in metrics.items():
            self.history.append((name, int(step), float(value)))
            self.run.log_scalar(name, float(value), int(step))

    def replay(self, history) -> None:
        for name, step, value in history:
            self.history.append((name, step, value))
            self.run.log_scalar(name, value, step)


def observer_dir(run) -> Path | None:
    for obs in run.observers:
        if isinstance(obs, FileStorageObserver) and obs.dir:
            return Path(obs.dir)
    return None


def run_training(cfg: dict, run) -> float:
    """Train as configured; returns the final test-phase return on the meta-test tasks."""
    cfg = dict(cfg)
    validate_config(cfg)
    ckpt_dir = cfg["checkpoint_dir"] or observer_dir(run)
    resume_state = load_checkpoint(cfg["resume"], cfg) if cfg["resume"] else None
    trainer = KShotTrainer(cfg)
    log = MetricLog(run)
    if resume_state is not None:
        trainer.load_state_dict(resume_state["trainer"])
        log.replay(resume_state["metrics"])
        run.info["resumed_from"] = {"path": str(cfg["resume"]), "iteration": trainer.iteration}
    n_it = cfg["n_iterations"]
    bar = tqdm(total=n_it, initial=trainer.iteration, disable=not cfg["progress"],
               desc=f"{cfg['benchmark']}/{cfg['method']}/{cfg['adaptation']} seed={cfg['seed']}",
               unit="it")
    last_eval: dict[str, float] = {}
    trajectories: list[dict] = []
    while trainer.iteration < n_it:
        metrics = trainer.iterate()
        log.log(metrics, trainer.env_steps)
        done = trainer.iteration == n_it
        if trainer.iteration % cfg["eval_every"] == 0 or done:
            last_eval, trajectories = trainer.evaluate()
            log.log(last_eval, trainer.env_steps)
        if ckpt_dir and (trainer.iteration % cfg["checkpoint_every"] == 0 or done):
            save_checkpoint(ckpt_dir, {"trainer": trainer.state_dict(), "config": cfg,
                                       "metrics": log.history})
        bar.set_postfix(env_steps=trainer.env_steps,
                        test_return=round(last_eval.get("test/return", float("nan")), 2))
        bar.update(1)
    bar.close()
    if not last_eval:  # resumed from a finished run
        last_eval, trajectories = trainer.evaluate()
    run.info["final_eval"] = last_eval
    run.info["env_steps"] = trainer.env_steps
    run.info["adaptation_steps_per_task"] = cfg["trials"] * cfg["horizon"]
    _save_trajectories(run, ckpt_dir, trajectories)
    return float(last_eval["test/return"])


def _save_trajectories(run, ckpt_dir, trajectories) -> None:
    """The final evaluation's trials and test episodes per task (Fig. 3 is drawn from them)."""
    payload = json.dumps(trajectories)
    if ckpt_dir is not None and observer_dir(run) != Path(ckpt_dir):
        Path(ckpt_dir).mkdir(parents=True, exist_ok=True)
        (Path(ckpt_dir) / TRAJECTORY_ARTIFACT).write_text(payload)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / TRAJECTORY_ARTIFACT
        path.write_text(payload)
        run.add_artifact(str(path), TRAJECTORY_ARTIFACT)


@ex.main
def main(_config, _run):
    return run_training(_config, _run)


OBSERVER_FLAGS = ("-F", "--file_storage", "-m", "--mongo_db", "-s", "--sql", "-t", "--tiny_db",
                  "--s3", "--gcs", "-Q", "--queue")


def cli(argv: list[str]) -> None:
    if not any(a.split("=")[0] in OBSERVER_FLAGS for a in argv[1:]):
        ex.observers.append(FileStorageObserver("runs"))
    ex.run_commandline(argv)


if __name__ == "__main__":
    cli(sys.argv)
