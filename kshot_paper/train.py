"""Command-line entry point: ``python -m kshot_paper.train with nav2d quick seed=1``.

Sacred's own command line, so ``print_config``, ``-F DIR`` and ``-s sqlite:///runs.db`` (the
lock installs SQLAlchemy) work as usual. Observers that need a package the lock does not
install (``-m/--mongo_db`` needs pymongo, ``-t`` tinydb, ...) are refused with a message
before sacred tries to import it. Checkpoints are written only beside a file observer's record.
When no observer is named on the command line, runs are recorded by a FileStorageObserver into
``runs/`` (only here: tests and notebooks calling ``ex.run`` write nothing by surprise).

Resume a run (killed or finished early) with the same config plus ``resume=runs/<id>``: the new
run reloads the checkpoint, re-logs the metrics recorded so far and continues; its record ends
with the same metrics as an uninterrupted run of the same seed.
"""

from __future__ import annotations

import contextlib
import json
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from sacred.observers import FileStorageObserver
from tqdm.auto import tqdm

from kshot_paper import behaviour
from kshot_paper.checkpoint import (
    CheckpointLock,
    load_checkpoint,
    remove_stale_temps,
    save_checkpoint,
)
from kshot_paper.config import ex
from kshot_paper.trainer import KShotTrainer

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


def code_version() -> dict:
    """The git commit of the package's checkout and whether its code differs from it
    ({} outside a git checkout): a published record names the code that produced it."""
    root = Path(__file__).resolve().parents[1]
    try:
        head = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], check=True,
                              capture_output=True, text=True, timeout=10).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--",
                                "kshot_paper"], check=True, capture_output=True, text=True,
                               timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return {}
    return {"commit": head, "uncommitted_changes": bool(dirty)}


def machine_info(device) -> dict:
    """Where the run trained: the device, torch's and Python's versions, the CPU model."""
    import platform

    import torch

    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    info = {"device": str(device), "torch": str(torch.__version__),
            "python": platform.python_version(), "cpu": cpu}
    if device.type == "cuda":
        info["gpu"] = torch.cuda.get_device_name(device)
    return info


class Terminated(KeyboardInterrupt):
    """SIGTERM (or SIGINT) arrived: sacred records a KeyboardInterrupt as INTERRUPTED."""

    def __init__(self, signum: int):
        super().__init__(f"stopped by {signal.Signals(signum).name}")
        self.signum = signum


STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT)
#: signals that arrived while sacred set a run up or wrote its final record (command line)
_deferred: list[int] = []


@contextlib.contextmanager
def interrupted_by_signals():
    """SIGTERM and SIGINT raise :class:`Terminated` while training, so that the run is recorded
    INTERRUPTED (a killed checkpoint write removes its temp file; the last checkpoint stays).
    SIGINT too, since a shell starts background jobs with SIGINT ignored. One that arrived
    before training began (:func:`deferring_signals`) stops the run here, before any work."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def stop(signum, frame):
        raise Terminated(signum)

    previous = {s: signal.signal(s, stop) for s in STOP_SIGNALS}
    try:
        if _deferred:
            raise Terminated(_deferred.pop(0))
        yield
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)


@contextlib.contextmanager
def deferring_signals():
    """Around the whole command: SIGTERM and SIGINT are held back while sacred creates the run
    and while it writes the final record (where the default action would kill the process and
    leave a record RUNNING for good); training itself is interrupted at once
    (:func:`interrupted_by_signals`). A signal held back stops the run before training, or
    ends the command with 128 + its number once the record is final."""
    def hold(signum, frame):
        _deferred.append(signum)

    previous = {s: signal.signal(s, hold) for s in STOP_SIGNALS}
    _deferred.clear()
    try:
        yield _deferred
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
        _deferred.clear()  # a signal held past the command is the command's, not the next's


def run_training(cfg: dict, run) -> float:
    """Train as configured; returns the final test-phase return on the meta-test tasks."""
    with interrupted_by_signals():
        return _train(cfg, run)


def _train(cfg: dict, run) -> float:
    cfg = dict(cfg)
    trainer = KShotTrainer(cfg)  # validates the config before any work
    ckpt_dir = cfg["checkpoint_dir"] or observer_dir(run)
    with contextlib.ExitStack() as held:
        if ckpt_dir:  # one writer per checkpoint folder, for the run's whole life
            held.enter_context(CheckpointLock(ckpt_dir))
        return _train_locked(cfg, run, trainer, ckpt_dir)


def _train_locked(cfg: dict, run, trainer: KShotTrainer, ckpt_dir) -> float:
    resume_state = None
    if cfg["resume"]:
        source = (Path(cfg["resume"]).parent if Path(cfg["resume"]).is_file()
                  else Path(cfg["resume"]))
        own = ckpt_dir is not None and source.resolve() == Path(ckpt_dir).resolve()
        # refused while the source run still writes there (its lock)
        with contextlib.nullcontext() if own or not source.is_dir() else CheckpointLock(source):
            resume_state = load_checkpoint(cfg["resume"], cfg)
            remove_stale_temps(source)
    run.info["code"] = code_version()
    run.info["machine"] = machine_info(trainer.device)
    cpu_start = time.process_time()
    log = MetricLog(run)
    if resume_state is not None:
        trainer.load_state_dict(resume_state["trainer"])
        log.replay(resume_state["metrics"])
        run.info["resumed_from"] = {"path": str(cfg["resume"]), "iteration": trainer.iteration}
    n_it, max_steps = cfg["n_iterations"], cfg.get("max_env_steps")
    by_steps = max_steps is not None  # progress in env steps, else in iterations
    bar = tqdm(total=max_steps if by_steps else n_it,
               initial=trainer.env_steps if by_steps else trainer.iteration,
               disable=not cfg["progress"], unit="step" if by_steps else "it",
               desc=f"{cfg['benchmark']}/{cfg['method']}/{cfg['adaptation']} seed={cfg['seed']}")
    last_eval: dict[str, float] = {}
    trajectories: list[dict] = []
    if resume_state is not None and "final_eval" in resume_state:  # resumed after its end
        last_eval = resume_state["final_eval"]["metrics"]
        trajectories = resume_state["final_eval"]["trajectories"]
    # per-step measures of some evaluations (MuJoCo): kept in checkpoints, written at the end
    kept = dict(resume_state.get("behaviour", {})) if resume_state is not None else {}
    measured = cfg["benchmark"] in behaviour.BENCHMARKS

    def evaluate(final: bool) -> tuple[dict[str, float], list[dict]]:
        metrics, trajs = trainer.evaluate()
        if measured and behaviour.due(trainer.env_steps, kept, final):
            kept[str(trainer.env_steps)] = behaviour.evaluation_measures(
                cfg["benchmark"], trajs, cfg["horizon"])
        return metrics, trajs

    def finished() -> bool:  # the iteration cap, or the env-step budget when one is set
        return trainer.iteration >= n_it or (by_steps and trainer.env_steps >= max_steps)

    while not finished():
        metrics = trainer.iterate()
        log.log(metrics, trainer.env_steps)
        done = finished()
        if trainer.iteration % cfg["eval_every"] == 0 or done:
            last_eval, trajectories = evaluate(done)
            log.log(last_eval, trainer.env_steps)
        if ckpt_dir and (trainer.iteration % cfg["checkpoint_every"] == 0 or done):
            state = {"trainer": trainer.state_dict(), "config": cfg, "metrics": log.history,
                     "behaviour": kept}
            if done:  # a resume from here reports this evaluation instead of drawing anew
                state["final_eval"] = {"metrics": last_eval, "trajectories": trajectories}
            save_checkpoint(ckpt_dir, state)
        bar.set_postfix(env_steps=trainer.env_steps,
                        test_return=round(last_eval.get("test/return", float("nan")), 2))
        bar.update(trainer.env_steps - bar.n if by_steps else 1)
    bar.close()
    if not last_eval:  # resumed from a finished run
        last_eval, trajectories = evaluate(True)
    run.info["final_eval"] = last_eval
    run.info["env_steps"] = trainer.env_steps
    run.info["adaptation_steps_per_task"] = cfg["trials"] * cfg["horizon"]
    # this process's CPU time (a resumed run's earlier processes are not counted)
    run.info["cpu_minutes"] = (time.process_time() - cpu_start) / 60
    _save_trajectories(run, ckpt_dir, trajectories)
    if measured:
        _save_artifact(run, ckpt_dir, behaviour.ARTIFACT, json.dumps(kept))
    return float(last_eval["test/return"])


def _save_trajectories(run, ckpt_dir, trajectories) -> None:
    """The final evaluation's trials and test episodes per task (Fig. 3 is drawn from them)."""
    _save_artifact(run, ckpt_dir, TRAJECTORY_ARTIFACT, json.dumps(trajectories))


def _save_artifact(run, ckpt_dir, name: str, payload: str) -> None:
    """``payload`` as the run's artifact ``name`` (and beside a separate checkpoint folder)."""
    if ckpt_dir is not None and observer_dir(run) != Path(ckpt_dir):
        Path(ckpt_dir).mkdir(parents=True, exist_ok=True)
        (Path(ckpt_dir) / name).write_text(payload)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / name
        path.write_text(payload)
        run.add_artifact(str(path), name)


@ex.main
def main(_config, _run, env_kwargs):
    # env_kwargs is named so that sacred counts the keys a user adds to it as used (without
    # it, env_kwargs={'close_loophole': True} is refused with sacred's ConfigAddedError)
    return run_training(_config, _run)


OBSERVER_FLAGS = ("-F", "--file_storage", "-m", "--mongo_db", "-s", "--sql", "-t", "--tiny_db",
                  "--s3", "--gcs", "-Q", "--queue")


#: observer flags → the module sacred imports for them (not in environment.lock).
NEEDS_MODULE = {"-m": "pymongo", "--mongo_db": "pymongo", "-s": "sqlalchemy",
                "--sql": "sqlalchemy", "-t": "tinydb", "--tiny_db": "tinydb",
                "--s3": "boto3", "--gcs": "google.cloud.storage"}


def _unavailable_observer(argv: list[str]) -> str | None:
    """The message for the first observer flag whose module is not installed, else None."""
    import importlib.util

    for a in argv[1:]:
        if a == "with":  # what follows are config updates, not flags
            break
        flag = a.split("=")[0]
        module = NEEDS_MODULE.get(flag)
        if module is None:
            continue
        try:
            found = importlib.util.find_spec(module) is not None
        except ModuleNotFoundError:  # a missing parent package (google.cloud)
            found = False
        if not found:
            return (f"{flag} needs the Python package {module.split('.')[0]!r}, which "
                    "environment.lock does not install; record runs with the default file "
                    "observer (runs/) or -F DIR")
    return None


def cli(argv: list[str]) -> None:
    refused = _unavailable_observer(argv)
    if refused:
        print(f"error: {refused}", file=sys.stderr)
        raise SystemExit(2)
    if not any(a.split("=")[0] in OBSERVER_FLAGS for a in argv[1:]):
        ex.observers.append(FileStorageObserver("runs"))
    with deferring_signals() as held:
        try:
            ex.run_commandline(argv)
        except KeyboardInterrupt as err:  # recorded INTERRUPTED; the last checkpoint resumes it
            print(f"interrupted ({err or 'KeyboardInterrupt'}); continue with resume=<run dir>",
                  file=sys.stderr)
            sys.exit(128 + getattr(err, "signum", signal.SIGINT))
        if held:  # it arrived while sacred wrote the final record: the run is complete
            _exit_complete(held[0])
    for s in STOP_SIGNALS:  # from here to the exit, one says so instead of killing silently
        signal.signal(s, lambda signum, frame: _exit_complete(signum))


def _exit_complete(signum: int) -> None:
    name = signal.Signals(signum).name
    print(f"{name} arrived as the run finished; its record is complete", file=sys.stderr)
    sys.exit(128 + signum)


if __name__ == "__main__":
    cli(sys.argv)
