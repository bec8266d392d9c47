"""Batches of training runs (method × seed): on this machine, or on a Ray cluster.

Each run is ``python -m kshot_paper.train with <benchmark> <preset> ... -F <store>``, started
by a Ray task, so every run leaves a complete sacred record in the store, a FileStorage folder
that every node sees. Without an address (argument or ``RAY_ADDRESS``) Ray is a private local
instance on 127.0.0.1 with ``parallel`` CPUs, one run per CPU; with one, the runs spread over
that cluster (docs/cluster.md). A run whose config already has a COMPLETED record in the
store (or in ``publish_dir``, the committed records) is not repeated: re-running a notebook
loads what exists and trains only what is missing (``train=False`` never trains). A run that
was killed, or whose worker died, resumes from its last checkpoint in the store; a failed one
is retried up to ``retries`` times. With ``publish_dir`` every run that completes is copied
there at once, without its checkpoint, ready to commit (:func:`publish`). A lock file per run
keeps two live sweeps on one store from training the same run twice.

From the command line (long runs, a session at a time; Ctrl-C leaves every run resumable)::

    python -m kshot_paper.experiments --benchmark cheetah_dir --preset long kshot=3 none=3
    python -m kshot_paper.experiments --benchmark nav2d --preset quick --address HEAD:6379 \\
        --store /nfs/kshot/runs/quick/nav2d
"""

from __future__ import annotations

import argparse
import ast
import contextlib
import ctypes
import errno
import fcntl
import json
import logging
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path

from tqdm.std import tqdm  # text bars: no widget state left in executed notebooks

from kshot_paper.checkpoint import (
    CHECKPOINT_NAME,
    RESUMABLE_DIFFERENCES,
    _norm,
    remove_stale_temps,
)
from kshot_paper.records import Record, load_record, load_records, matches
from kshot_paper.records import publish as publish_record
from kshot_paper.rules import ADAPTATIONS

#: method name → (named configs, config updates) on top of ``<benchmark> <preset>``.
#: The K-shot rows are the adaptations' (:data:`kshot_paper.rules.ADAPTATIONS`), "kshot" the
#: config's default one (eq. (17)).
METHODS: dict[str, tuple[tuple[str, ...], dict]] = {
    **{a.sweep_name: ((), {} if name == "reparam" else {"adaptation": name})
       for name, a in ADAPTATIONS.items()},
    "oracle": (("oracle",), {}),
    "random": (("random",), {}),
}


@dataclass(frozen=True)
class RunSpec:
    benchmark: str
    preset: str
    method: str
    seed: int
    updates: tuple = ()

    def config_match(self) -> dict:
        named, updates = METHODS[self.method]
        match = {"benchmark": self.benchmark, "preset": self.preset, "seed": self.seed}
        match["method"] = "oracle" if "oracle" in named else "random" if "random" in named \
            else "kshot"
        match["adaptation"] = updates.get("adaptation", "none" if named else "reparam")
        match.update(dict(self.updates))
        return match

    def argv(self, runs_dir: Path, resume: Path | None = None) -> list[str]:
        named, updates = METHODS[self.method]
        words = [f"{k}={v!r}" if isinstance(v, str) else f"{k}={v}"
                 for k, v in {**updates, **dict(self.updates)}.items()]
        if resume is not None:
            words.append(f"resume={str(resume)!r}")
        return [sys.executable, "-m", "kshot_paper.train", "-l", "WARNING", "-F", str(runs_dir),
                "with", self.benchmark, self.preset, *named, f"seed={self.seed}",
                "progress=False", *words]

    @property
    def name(self) -> str:
        """The folder name of its published record, e.g. ``kshot_seed1``."""
        extra = "".join(f"_{k}-{'x'.join(map(str, v)) if isinstance(v, list | tuple) else v}"
                        for k, v in self.updates)
        return f"{self.method}_seed{self.seed}{extra}"


def expected_config(spec: RunSpec) -> dict:
    """The resolved config ``spec`` trains with (sacred's ``print_config``: nothing runs)."""
    from kshot_paper.config import resolved_config  # sacred: in the driver, not in workers

    named, updates = METHODS[spec.method]
    return resolved_config([spec.benchmark, spec.preset, *named],
                           {**updates, **dict(spec.updates), "seed": spec.seed})


#: Keys only the adaptation step reads: a run with ``adaptation="none"`` (context only, the
#: oracle, random) computes the same whatever they hold, so a preset's new step size leaves
#: its records current.
STEP_ONLY_KEYS = frozenset({"inner_lr", "first_order"})


def config_differences(config: dict, expected: dict) -> dict[str, tuple]:
    """``{key: (recorded, expected)}`` for the keys both configs hold that differ, other than
    those that leave what a run computes alone (:data:`RESUMABLE_DIFFERENCES`, and
    :data:`STEP_ONLY_KEYS` between two runs that take no adaptation step). A key only one
    side holds is not compared: records keep the keys of the code that wrote them."""
    keys = (set(config) & set(expected)) - RESUMABLE_DIFFERENCES
    if config.get("adaptation") == expected.get("adaptation") == "none":
        keys -= STEP_ONLY_KEYS
    return {k: (config[k], expected[k]) for k in sorted(keys)
            if _norm(config[k]) != _norm(expected[k])}


def existing(spec: RunSpec, runs_dir: Path, expected: dict | None = None) -> Record | None:
    """The newest COMPLETED record of ``spec`` under ``runs_dir``; with ``expected`` (its
    :func:`expected_config`), only one trained with that config."""
    found = load_records(runs_dir, status="COMPLETED", **spec.config_match()) \
        if Path(runs_dir).exists() else []
    if expected is not None:
        found = [r for r in found if not config_differences(r.config, expected)]
    return found[-1] if found else None


def stale_records(specs: list[RunSpec], publish_dir: str | Path,
                  expected: list[dict]) -> list[str]:
    """One line per spec whose published folder holds a record of another config (the preset
    changed since it ran): naming the folder and each key as recorded → as configured now."""
    lines = []
    for spec, exp in zip(specs, expected, strict=True):
        dest = Path(publish_dir) / spec.name
        if not (dest / "config.json").exists():
            continue
        rec = load_record(dest, strict=False)
        differ = config_differences(rec.config, exp)
        if differ:
            lines.append(f"{dest}: " + ", ".join(f"{k}: {old!r} -> {new!r}"
                                                  for k, (old, new) in differ.items()))
    return lines


def _run_id(path: Path) -> tuple:
    return (0, int(path.name)) if path.name.isdigit() else (1, path.name)


def resumable(spec: RunSpec, runs_dir: Path) -> Path | None:
    """The newest unfinished run of ``spec`` under ``runs_dir`` that left a checkpoint."""
    if not Path(runs_dir).exists():
        return None
    unfinished = [r for r in load_records(runs_dir, status=None, **spec.config_match())
                  if r.status != "COMPLETED" and (r.path / CHECKPOINT_NAME).exists()]
    return max((r.path for r in unfinished), key=_run_id, default=None)


def remove_dead_temps(spec: RunSpec, runs_dir: Path) -> list[Path]:
    """The temp files that runs of ``spec`` killed inside their first checkpoint write left
    (no checkpoint, so nothing resumes them and no later save removes them). Called with the
    spec's lock held: no other sweep trains it, so those runs are dead."""
    if not Path(runs_dir).exists():
        return []
    removed = []
    for rec in load_records(runs_dir, status=None, **spec.config_match()):
        if rec.status != "COMPLETED" and not (rec.path / CHECKPOINT_NAME).exists():
            removed += remove_stale_temps(rec.path)
    return removed


def publish(record: Record, dest: str | Path) -> Path:
    """Copy a COMPLETED run into ``dest`` (a committed records folder) with
    :func:`kshot_paper.records.publish`: no checkpoint, no ``_sources``, no machine paths, and
    for MuJoCo no trajectories (megabytes, and no figure draws them)."""
    if record.status != "COMPLETED":
        raise ValueError(f"{record.path} is {record.status}; only COMPLETED runs are published")
    return publish_record(record.path, dest,
                          trajectories=record.config.get("benchmark") == "nav2d")


def found(spec: RunSpec, store: str | Path, publish_dir: str | Path | None = None,
          expected: dict | None = None) -> Record | None:
    """The COMPLETED record of ``spec``: its published copy, else the store's (published at
    once when ``publish_dir`` lacks it: a sweep stopped between the two steps loses nothing).
    With ``expected``, only records trained with that config count."""
    if publish_dir is not None:
        rec = existing(spec, publish_dir, expected)
        if rec is not None:
            return rec
    rec = existing(spec, store, expected)
    if rec is not None and publish_dir is not None:
        rec = load_record(publish(rec, Path(publish_dir) / spec.name))
    return rec


# --- one run: the body of a Ray task (plain Python; it runs where Ray places it) ----------

class StaleRecordError(ValueError):
    """A published record of a spec was trained with another config than the spec's now."""


class RunFailed(RuntimeError):
    """A training subprocess exited non-zero, or left no COMPLETED record."""


class RunLock:
    """An exclusive ``fcntl.flock`` on ``<store>/locks/<benchmark>-<preset>-<name>.lock``.

    Held by the task and by its training subprocess (which inherits the descriptor), so the
    lock is free only once both are gone; the file says who holds it (host, pids, since).
    Over NFS, Linux emulates flock with byte-range locks, which every client sees but which
    belong to the task's process alone (the subprocess dies with it: ``_child_setup``).
    """

    def __init__(self, spec: RunSpec, store: str | Path):
        self.path = Path(store) / "locks" / f"{spec.benchmark}-{spec.preset}-{spec.name}.lock"
        self.fd: int | None = None

    def acquire(self, wait: float = 0.0) -> bool:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        deadline = time.monotonic() + wait
        while True:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                self.fd = fd
                self.note()
                return True
            except OSError as err:
                if err.errno not in (errno.EAGAIN, errno.EACCES) or time.monotonic() >= deadline:
                    os.close(fd)
                    if err.errno in (errno.EAGAIN, errno.EACCES):
                        return False
                    raise
            time.sleep(0.2)

    def note(self, **extra) -> None:
        """Write who holds the lock into the lock file."""
        holder = {"host": socket.gethostname(), "pid": os.getpid(),
                  "since": datetime.now(UTC).isoformat(timespec="seconds"), **extra}
        os.ftruncate(self.fd, 0)
        os.pwrite(self.fd, (json.dumps(holder) + "\n").encode(), 0)

    def held(self) -> bool:
        """Whether a live process holds the lock now (tested with a shared lock taken and
        dropped at once; a missing lock file is not created)."""
        try:
            fd = os.open(self.path, os.O_RDONLY)
        except FileNotFoundError:
            return False
        try:
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
            return False
        except OSError as err:
            if err.errno in (errno.EAGAIN, errno.EACCES):
                return True
            raise
        finally:
            os.close(fd)

    def holder(self) -> dict:
        try:
            return json.loads(self.path.read_text() or "{}")
        except (OSError, ValueError):
            return {}

    def release(self) -> None:
        """Close the descriptor: the lock goes once the subprocess has closed its copy too
        (never LOCK_UN, which would free it under a subprocess still running)."""
        if self.fd is not None:
            os.close(self.fd)
            self.fd = None


_PR_SET_PDEATHSIG = 1
_LIBC = ctypes.CDLL(None, use_errno=True) if sys.platform.startswith("linux") else None


def _child_setup() -> None:  # runs in the forked child before exec
    if _LIBC is not None:  # the run dies with the task's worker: no orphan trains on
        _LIBC.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
    # Ray workers block SIGINT, and a shell's background job ignores it; the run needs it
    # (sacred turns it into an INTERRUPTED record).
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def run_one(spec: RunSpec, store: str, publish_dir: str | None = None,
            lock_wait: float = 10.0, stop_grace: float = 60.0,
            expected: dict | None = None) -> dict:
    """Train ``spec`` into ``store`` unless it is done or another sweep holds its lock.

    Returns ``{"status": "completed" | "skipped" | "busy", ...}``; raises :class:`RunFailed`
    when the run fails. ``expected`` (the spec's :func:`expected_config`) keeps records of
    another config from counting as done. A KeyboardInterrupt (``ray.cancel``, Ctrl-C) is
    passed on to the run as SIGINT, so its record says INTERRUPTED and its checkpoint stays
    for a resume.
    """
    store_path = Path(store)
    lock = RunLock(spec, store_path)
    if not lock.acquire(wait=lock_wait):  # a live sweep trains it; the caller waits
        return {"status": "busy", "holder": lock.holder()}
    try:
        rec = found(spec, store_path, publish_dir, expected)
        if rec is not None:
            return {"status": "skipped", "path": str(rec.path)}
        resume = resumable(spec, store_path)
        if resume is None:
            remove_dead_temps(spec, store_path)
        logs = store_path / "logs"
        logs.mkdir(parents=True, exist_ok=True)
        log = logs / f"{spec.benchmark}-{spec.name}.log"
        with open(log, "a") as fh:
            fh.write(f"== {datetime.now(UTC).isoformat(timespec='seconds')} on "
                     f"{socket.gethostname()} (pid {os.getpid()})"
                     f"{f', resuming {resume}' if resume else ''}\n")
            fh.flush()
            proc = subprocess.Popen(spec.argv(store_path, resume), stdout=fh,
                                    stderr=subprocess.STDOUT, pass_fds=(lock.fd,),
                                    preexec_fn=_child_setup)
        try:
            lock.note(run_pid=proc.pid)
            code = None
            while code is None:  # short waits: Ray's cancel is seen between two of them
                with contextlib.suppress(subprocess.TimeoutExpired):
                    code = proc.wait(timeout=0.5)
        except KeyboardInterrupt:
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(timeout=stop_grace)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
            raise
        if code != 0:
            raise RunFailed(f"exit {code}; log {log}:\n{log.read_text()[-1500:]}")
        done = existing(spec, store_path, expected)
        if done is None:
            raise RunFailed(f"exit 0 but no COMPLETED record in {store_path}; log {log}")
        if publish_dir is not None:
            done = load_record(publish(done, Path(publish_dir) / spec.name))
        return {"status": "completed", "path": str(done.path),
                "test_return": done.info["final_eval"]["test/return"],
                "env_steps": done.info["env_steps"],
                "resumed_from": done.info.get("resumed_from", {}).get("path"),
                "host": socket.gethostname()}
    finally:
        lock.release()


# --- Ray: a private local instance, or a cluster by address -------------------------------

#: Ray's switch for single-machine clusters (named for Windows and macOS, where it is the
#: default): "0" makes every Ray address 127.0.0.1 and binds every port to the loopback.
_LOOPBACK_ENV = "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"
#: tries to start the local Ray: on a machine loaded several times over (measured: load 12 on
#: 2 cores) its raylet can miss Ray's fixed 30 s to register, and a second start succeeds
START_TRIES = 3


@contextlib.contextmanager
def ray_session(address: str | None = None, parallel: int | None = None):
    """Ray for a sweep: an already initialised Ray as it is; else attach to ``address`` (or
    ``RAY_ADDRESS``); else start a private instance on 127.0.0.1 with ``parallel`` CPUs
    (default: every core) and shut it down at the end."""
    import ray

    if ray.is_initialized():
        yield ray
        return
    address = address or os.environ.get("RAY_ADDRESS") or None
    if address:
        ray.init(address=address, logging_level=logging.WARNING, log_to_driver=False)
        try:
            yield ray
        finally:
            ray.shutdown()
        return
    from ray._private import ray_constants  # read when Ray picks its addresses

    saved = os.environ.get(_LOOPBACK_ENV), ray_constants.ENABLE_RAY_CLUSTER
    os.environ[_LOOPBACK_ENV] = "0"  # for Ray's own processes, which read it at import
    ray_constants.ENABLE_RAY_CLUSTER = False
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    # Ray raises its workers' niceness by 15 (to 19 under `nice -n 10`), so the runs of a
    # sweep started under `nice` would lose the CPU to everything else; 0 keeps them at the
    # sweep's own niceness (a cluster's workers follow what `ray start` was given)
    os.environ.setdefault("RAY_worker_niceness", "0")
    # Ray's token authentication would otherwise write a token into ~/.ray for this private
    # instance: give it one of this process (its own processes inherit it)
    # (a token already at home, or one the user set, is Ray's to use as it is)
    own_token = not (os.environ.get("RAY_AUTH_TOKEN") or os.environ.get("RAY_AUTH_TOKEN_PATH")
                     or (Path.home() / ".ray" / "auth_token").exists())
    if own_token:  # one per process: Ray's client keeps the first token it loads
        os.environ["RAY_AUTH_TOKEN"] = _process_token()
    session_dir = None
    try:
        for attempt in range(1, START_TRIES + 1):
            try:
                ray.init(address="local", num_cpus=parallel or os.cpu_count(),
                         include_dashboard=False, object_store_memory=128 * 1024**2,
                         logging_level=logging.WARNING, log_to_driver=False)
                break
            except Exception as err:  # Ray gives its raylet a fixed 30 s to register
                if "timed out during startup" not in str(err) or attempt == START_TRIES:
                    raise
                ray.shutdown()
        session_dir = _session_dir(ray)
        yield ray
    finally:
        ray.shutdown()
        if session_dir is not None:  # its logs and sockets, in the system's temp folder
            shutil.rmtree(session_dir, ignore_errors=True)
        if own_token:
            os.environ.pop("RAY_AUTH_TOKEN", None)
        ray_constants.ENABLE_RAY_CLUSTER = saved[1]
        if saved[0] is None:
            os.environ.pop(_LOOPBACK_ENV, None)
        else:
            os.environ[_LOOPBACK_ENV] = saved[0]


_TOKEN: list[str] = []


def _process_token() -> str:
    """The auth token of this process's private Ray instances (drawn once)."""
    if not _TOKEN:
        import secrets

        _TOKEN.append(secrets.token_hex(32))
    return _TOKEN[0]


def _session_dir(ray) -> Path | None:
    """The folder of the running private Ray session (None where Ray does not say)."""
    try:
        return Path(ray._private.worker._global_node.get_session_dir_path())
    except AttributeError:
        return None


def say(line: str, bar: tqdm | None = None) -> None:
    """One progress line on stdout (where papermill's ``stdout_file`` streams a notebook's
    lines to the terminal), the bars cleared around it."""
    with tqdm.external_write_mode() if bar is not None else contextlib.nullcontext():
        print(line, flush=True)


def _minutes(m: float) -> str:
    return f"{m:.0f} min" if m >= 1 else f"{60 * m:.0f} s"


class SweepProgress:
    """The lines a sweep prints: how many runs it trains and about how long that takes, then
    one line per finished run: n of N, what it gave, the time since the start and an estimate
    of what is left.

    Before a run finishes the estimate comes from ``recorded`` (minutes the runs' COMPLETED
    records took, None where unknown); after, from this sweep's own runs: each is taken to
    have started when a slot came free (the first ``slots`` at the start), to last as long as
    the finished ones did on average, and the runs not yet started fill the slots as they
    free up, so runs that started together are not counted as if one followed the other."""

    def __init__(self, total: int, slots: int, recorded: list[float | None] = (),
                 clock=time.monotonic):
        if total < 1 or slots < 1:
            raise ValueError(f"a sweep's progress needs total ≥ 1 and slots ≥ 1, got "
                             f"total={total}, slots={slots}")
        self.total, self.slots, self.clock = total, min(slots, total), clock
        known = sorted(m for m in recorded if m is not None)
        self.recorded = known[len(known) // 2] if known else None  # the median
        self.done = 0
        self.start = clock()
        self.running = [self.start] * self.slots  # start times of the runs in flight
        self.started = self.slots
        self.durations: list[float] = []

    def start_line(self) -> str:
        line = f"training {self.total} runs, {self.slots} at a time"
        if self.recorded is None:
            return line + "; the first run to finish sets the estimate"
        waves = -(-self.total // self.slots)
        return (line + f"; about {_minutes(waves * self.recorded)} (recorded runs took "
                f"{_minutes(self.recorded)} each)")

    def finished(self, name: str, what: str) -> str:
        self.done += 1
        now = self.clock()
        self.durations.append(now - (self.running.pop(0) if self.running else self.start))
        if self.started < self.total:  # its slot takes the next run
            self.running.append(now)
            self.started += 1
        left = self.total - self.done
        rest = self._left(now) if left else 0.0
        tail = ("the last one" if not left else "the rest due about now" if rest < 60
                else f"about {_minutes(rest / 60)} left")
        return (f"[{self.done}/{self.total}] {name}: {what} "
                f"({_minutes((now - self.start) / 60)} in; {tail})")

    def _left(self, now: float) -> float:
        """Seconds until the last run ends, at the finished runs' mean duration."""
        mean = sum(self.durations) / len(self.durations)
        free = sorted(max(t + mean, now) for t in self.running) or [now]
        for _ in range(self.total - self.started):  # each takes the first slot to free up
            free.append(free.pop(0) + mean)
            free.sort()
        return max(free) - now


@dataclass
class SweepResult:
    """What a sweep did, per run (aligned with ``specs``): its record, its status
    ("completed" by this sweep, "skipped": COMPLETED before or by another sweep, "failed",
    or None: not finished, resumable) and, for a failed run, its last error."""

    specs: list[RunSpec]
    records: list[Record | None] = field(default_factory=list)
    status: list[str | None] = field(default_factory=list)
    errors: dict[int, str] = field(default_factory=dict)
    interrupted: bool = False

    def __post_init__(self):
        self.records = self.records or [None] * len(self.specs)
        self.status = self.status or [None] * len(self.specs)

    def count(self, status: str | None) -> int:
        return sum(s == status for s in self.status)

    @property
    def exit_status(self) -> int:
        if self.interrupted:
            return 130
        return 1 if self.count("failed") or self.count(None) else 0

    def summary(self) -> str:
        text = (f"{len(self.specs)} runs: {self.count('completed')} completed, "
                f"{self.count('failed')} failed, {self.count('skipped')} skipped")
        if self.count(None):
            text += f", {self.count(None)} not finished (resumable)"
        return text + (" (interrupted)" if self.interrupted else "")


def _reason(err: BaseException) -> str:
    cause = getattr(err, "cause", None) or err
    text = str(cause).strip() or type(cause).__name__
    return f"{type(cause).__name__}: {text}"


@dataclass(frozen=True)
class SweepOptions:
    """How a sweep runs its runs: on the Ray cluster at ``address`` (default ``RAY_ADDRESS``),
    else on a private Ray on this machine with ``parallel`` CPUs (default: one per core); a
    failed or lost run up to ``retries`` more times; a run that another live sweep holds asked
    about again every ``busy_poll`` s; a stopped run given ``stop_grace`` s to write its record
    after SIGINT."""

    address: str | None = None
    parallel: int | None = None
    retries: int = 2
    busy_poll: float = 30.0
    stop_grace: float = 60.0


def sweep(specs: list[RunSpec], store: str | Path, publish_dir: str | Path | None = None,
          options: SweepOptions | None = None) -> SweepResult:
    """Make sure every spec has a COMPLETED record in ``store``, each run a Ray task.

    Runs COMPLETED in ``publish_dir`` or ``store`` are skipped; the others are trained (a
    killed one resumes from its checkpoint), a failed or lost one (its worker or node died)
    up to ``options.retries`` more times, each retry resuming from the last checkpoint. A run
    that another live sweep holds is waited for (checked every ``options.busy_poll`` s).
    Ctrl-C stops the sweep: running runs get SIGINT (INTERRUPTED records, checkpoints kept)
    and the result says ``interrupted``. Ray starts only when there is something to run
    (:class:`SweepOptions`: where and how).

    Raises :class:`StaleRecordError` before anything runs when a spec's published folder
    holds a record trained with another config than the spec's now (a preset changed).
    """
    options = options or SweepOptions()
    expected = [expected_config(spec) for spec in specs]
    if publish_dir is not None:
        _refuse_stale(specs, publish_dir, expected)
    store = Path(store)
    store.mkdir(parents=True, exist_ok=True)
    result, todo = _skip_completed(specs, store, publish_dir, expected)
    if not todo:
        return result
    desc = ", ".join(sorted({f"{specs[i].benchmark}/{specs[i].preset}" for i in todo}))
    bar = tqdm(total=len(todo), desc=f"{desc} runs", unit="run")
    tasks = _SweepTasks(result, expected, store, publish_dir, options, bar)
    try:
        with ray_session(options.address, options.parallel) as ray:
            tasks.run(ray, todo)
    except KeyboardInterrupt:  # during Ray's start or the stop: Ray is shut down
        result.interrupted = True
    finally:
        bar.close()
    return result


def _refuse_stale(specs: list[RunSpec], publish_dir: str | Path, expected: list[dict]) -> None:
    """:class:`StaleRecordError` naming every published record of another config than its
    spec's now."""
    stale = stale_records(specs, publish_dir, expected)
    if stale:
        raise StaleRecordError(
            f"{len(stale)} published records were trained with another config than the "
            f"preset's now, and would be neither skipped nor overwritten:\n  "
            + "\n  ".join(stale) + "\nMove them out of the way (to keep them as a "
            "reference), or give the old values with --set (run_grid: Grid(updates=)) to "
            "extend that set; nothing was run")


def _skip_completed(specs: list[RunSpec], store: Path, publish_dir: str | Path | None,
                    expected: list[dict]) -> tuple[SweepResult, list[int]]:
    """The sweep's result with the runs COMPLETED before marked skipped (and said so), and the
    indices of the runs still to train."""
    result = SweepResult(list(specs))
    todo = []
    for i, spec in enumerate(specs):
        result.records[i] = found(spec, store, publish_dir, expected[i])
        if result.records[i] is None:
            todo.append(i)
        else:
            result.status[i] = "skipped"
    skipped = [i for i in range(len(specs)) if result.status[i] == "skipped"]
    if skipped:
        say(f"skipped {len(skipped)} of {len(specs)} runs, COMPLETED before: "
            + ", ".join(specs[i].name for i in skipped))
    return result, todo


class _SweepTasks:
    """A sweep's Ray tasks: submits one per run to train, collects what each gave into the
    result (one progress line each), retries a failed one, waits for one that another sweep
    holds, and on Ctrl-C stops them all."""

    def __init__(self, result: SweepResult, expected: list[dict], store: Path,
                 publish_dir: str | Path | None, options: SweepOptions, bar: tqdm):
        self.result, self.specs, self.expected = result, result.specs, expected
        self.store, self.options, self.bar = store, options, bar
        self.args = (str(store.resolve()), str(Path(publish_dir).resolve()) if publish_dir
                     else None)
        self.pending: dict = {}  # object ref → spec index
        self.attempts = [0] * len(self.specs)
        self.waiting: list[tuple[float, int]] = []  # (when to ask again, index): busy runs

    def run(self, ray, todo: list[int]) -> None:
        """Train the runs ``todo`` (spec indices) on ``ray`` until each has an outcome."""
        self.ray = ray
        cpus = int(ray.cluster_resources().get("CPU", 0))
        say(f"Ray at {ray.get_runtime_context().gcs_address}: {cpus} CPUs", self.bar)
        recorded = [training_minutes(self.result.records[i])
                    for i in range(len(self.specs)) if self.result.status[i] == "skipped"]
        self.progress = SweepProgress(len(todo), cpus or 1, recorded)
        say(self.progress.start_line(), self.bar)
        self.task = ray.remote(num_cpus=1, max_retries=0)(run_one)
        for i in todo:
            self.submit(i)
        try:
            while self.pending or self.waiting:
                for item in [w for w in self.waiting if w[0] <= time.monotonic()]:
                    self.waiting.remove(item)
                    self.submit(item[1], attempt=False)
                if not self.pending:  # only runs that another sweep holds
                    time.sleep(0.5)
                    continue
                ready, _ = ray.wait(list(self.pending), num_returns=1, timeout=0.5)
                for ref in ready:
                    self.collect(ref)
        except KeyboardInterrupt:
            self.stop()

    def submit(self, i: int, attempt: bool = True) -> None:
        self.attempts[i] += attempt
        self.pending[self.task.remote(self.specs[i], *self.args,
                                      stop_grace=self.options.stop_grace,
                                      expected=self.expected[i])] = i

    def collect(self, ref) -> None:
        """What the finished task ``ref`` gave: a record, an error or a run another sweep holds."""
        i = self.pending.pop(ref)
        try:
            out = self.ray.get(ref)
        except self.ray.exceptions.RayError as err:
            self.failed(i, _reason(err))
            return
        if out["status"] == "busy":
            self.busy(i, out)
            return
        self.finished(i, out)

    def failed(self, i: int, reason: str) -> None:
        name = self.specs[i].name
        if self.attempts[i] <= self.options.retries:
            say(f"{name}: attempt {self.attempts[i]} failed "
                f"({reason.splitlines()[0]}); retrying", self.bar)
            self.submit(i)
            return
        self.result.status[i], self.result.errors[i] = "failed", reason
        self.bar.update(1)
        say(self.progress.finished(name, f"FAILED after {self.attempts[i]} "
                                   f"attempts: {reason}"), self.bar)

    def busy(self, i: int, out: dict) -> None:
        if not any(j == i for _, j in self.waiting):
            who = out["holder"]
            say(f"{self.specs[i].name}: another sweep runs it (host {who.get('host')}, pid "
                f"{who.get('pid')}); waiting for it", self.bar)
        self.waiting.append((time.monotonic() + self.options.busy_poll, i))

    def finished(self, i: int, out: dict) -> None:
        name = self.specs[i].name
        self.result.records[i] = load_record(out["path"])
        self.result.status[i] = out["status"]
        self.bar.update(1)
        if out["status"] == "skipped":
            say(self.progress.finished(name, "COMPLETED by another sweep"), self.bar)
            return
        resumed = (f", resumed from run {Path(out['resumed_from']).name}"
                   if out["resumed_from"] else "")
        say(self.progress.finished(name, f"test return {out['test_return']:.2f} "
                                   f"after {out['env_steps']} env steps{resumed}"), self.bar)

    def stop(self) -> None:
        """Ctrl-C: every pending run gets SIGINT; returns once each is stopped, resumable."""
        self.result.interrupted = True
        say(f"stopping: {len(self.pending)} runs get SIGINT and stay resumable", self.bar)
        for ref in self.pending:
            self.ray.cancel(ref)
        # A cancelled ref is ready at once; the run is stopped when its lock is free
        # (task and subprocess gone), and only then may Ray shut down.
        deadline = time.monotonic() + self.options.stop_grace + 5
        for i in self.pending.values():
            lock = RunLock(self.specs[i], self.store)
            if lock.acquire(wait=max(0.0, deadline - time.monotonic())):
                lock.release()


# --- what a sweep would do, without doing it -----------------------------------------

def training_minutes(record: Record) -> float | None:
    """Wall-clock minutes a whole run of ``record``'s config took, from its ``run.json``
    times; a resumed run's segment is scaled to the full run by the iterations it did."""
    try:
        run = json.loads((record.path / "run.json").read_text())
        took = (datetime.fromisoformat(run["stop_time"])
                - datetime.fromisoformat(run["start_time"])).total_seconds() / 60
    except (OSError, KeyError, TypeError, ValueError):
        return None
    total = record.config.get("n_iterations")
    start = (record.info.get("resumed_from") or {}).get("iteration", 0)
    if not total or start >= total:
        return None
    return took * total / (total - start)


def _last_env_steps(record: Record) -> int | None:
    steps = record.metric("test/return")["step"]
    return int(steps.max()) if len(steps) else None


def steps_per_minute(run_dir: str | Path) -> float | None:
    """Env steps a minute of a run in progress, over the evaluations this segment of it logged
    (a resumed run's replayed metrics carry the time of the resume, so the first minute of a
    segment is left out); None before it has two evaluations or while its files are cut short."""
    try:
        run = json.loads((Path(run_dir) / "run.json").read_text())
        curve = json.loads((Path(run_dir) / "metrics.json").read_text())["test/return"]
        start = datetime.fromisoformat(run["start_time"]).timestamp()
        times = [datetime.fromisoformat(t).timestamp() for t in curve["timestamps"]]
        steps = curve["steps"]
    except (OSError, KeyError, TypeError, ValueError):
        return None
    own = [i for i, t in enumerate(times) if t > start + 60]
    if len(own) < 2 or times[own[-1]] <= times[own[0]]:
        return None
    return 60 * (steps[own[-1]] - steps[own[0]]) / (times[own[-1]] - times[own[0]])


def plan(specs: list[RunSpec], store: str | Path,
         publish_dir: str | Path | None = None) -> list[dict]:
    """What :func:`sweep` would do with ``specs``, without training, publishing or locking
    anything: one row per spec with its ``state`` (``committed``, ``completed`` (in the store,
    not yet published), ``stale`` (published with another config), ``running`` (another
    sweep holds it), ``resume`` (from a checkpoint) or ``new``),
    ``where`` (the record or checkpoint), ``env_steps`` (at its last evaluation) and
    ``minutes``: what a COMPLETED record of the same method and benchmark took, on the CPU
    named in ``cpu`` (None where no such record exists); for a run in progress ``rate``, its
    env steps a minute, and for it and a run to resume ``left``, the minutes it still needs
    (from that rate, else from ``minutes``; None where neither is known or the budget is not
    counted in env steps)."""
    store = Path(store)
    rows = []
    for spec in specs:
        exp = expected_config(spec)
        row = {"run": spec.name, "method": spec.method, "seed": spec.seed, "state": "new",
               "where": None, "env_steps": None, "minutes": None, "cpu": None,
               "rate": None, "left": None, "budget": exp.get("max_env_steps")}
        published = Path(publish_dir) / spec.name if publish_dir else None
        if published is not None and stale_records([spec], publish_dir, [exp]):
            row.update(state="stale", where=str(published))
        elif (rec := existing(spec, publish_dir, exp) if publish_dir else None) is not None:
            row.update(state="committed", where=str(rec.path), env_steps=_last_env_steps(rec))
        elif (rec := existing(spec, store, exp)) is not None:
            row.update(state="completed", where=str(rec.path), env_steps=_last_env_steps(rec))
        elif (ckpt := resumable(spec, store)) is not None:
            rec = load_record(ckpt, strict=False)
            running = RunLock(spec, store).held()
            row.update(state="running" if running else "resume", where=str(ckpt),
                       env_steps=_last_env_steps(rec),
                       rate=steps_per_minute(ckpt) if running else None)
        elif RunLock(spec, store).held():
            row.update(state="running")
        rows.append(row)
    sources = [publish_dir, store] if publish_dir else [store]
    done = [r for d in sources if Path(d).exists() for r in load_records(d)]
    for row, spec in zip(rows, specs, strict=True):
        match = _timing_match(spec)
        times = [(m, r) for r in done if matches(r.config, **match)
                 and (m := training_minutes(r)) is not None]
        if times:
            minutes, rec = times[-1]
            row["minutes"] = round(minutes, 1)
            row["cpu"] = json.loads((rec.path / "run.json").read_text()).get(
                "host", {}).get("cpu")
        row["left"] = _minutes_left(row)
    return rows


def _minutes_left(row: dict) -> float | None:
    budget, done = row["budget"], row["env_steps"] or 0
    if row["state"] not in ("running", "resume") or not budget:
        return None
    if row["rate"]:
        return round(max(budget - done, 0) / row["rate"], 1)
    if row["minutes"] is not None:
        return round(row["minutes"] * max(1 - done / budget, 0), 1)
    return None


def _timing_match(spec: RunSpec) -> dict:
    """The config keys that set a run's cost: the method's, not its seed or step size."""
    match = spec.config_match()
    match.pop("seed")
    return match


def format_plan(rows: list[dict]) -> str:
    """The ``--plan`` table, one line per run, and what is left in all."""
    words = {"committed": "committed", "completed": "completed, to publish",
             "stale": "published with another config", "running": "running now",
             "resume": "resumes", "new": "to run"}
    lines = []
    for r in rows:
        text = f"{r['run']:<24} {words[r['state']]}"
        if r["env_steps"] is not None:
            text += f" at {r['env_steps']:,} env steps"
        if r["where"] is not None:
            text += f" ({r['where']})"
        if r.get("rate"):
            text += f"; {r['rate'] / 1000:.1f} k env steps a minute"
        elif r["state"] in ("new", "resume", "running"):
            text += (f"; a full run took {r['minutes']:.0f} min on {r['cpu'] or 'its CPU'}"
                     if r["minutes"] is not None else "; no finished run to time it by")
        if r.get("left") is not None:
            text += f", about {r['left']:.0f} min left"
        lines.append(text)
    left = [r for r in rows if r["state"] in ("new", "resume", "running")]
    lines.append(f"{len(rows) - len(left)} of {len(rows)} runs done, {len(left)} left")
    return "\n".join(lines)


@dataclass(frozen=True)
class Grid:
    """What a grid trains: every (method, seed) of ``benchmark`` at ``preset``.

    ``methods`` maps a method name of :data:`METHODS` to its number of seeds (or is a list of
    names, each with ``seeds`` seeds); ``updates`` is a config update for every run.
    """

    benchmark: str
    preset: str
    methods: dict[str, int] | list[str]
    seeds: int | list[int] = 2
    updates: dict | None = None

    def specs(self) -> list[RunSpec]:
        """One :class:`RunSpec` per (method, seed), seeds 1, 2, …; a ValueError for a method
        that :data:`METHODS` does not name."""
        methods, seeds = self.methods, self.seeds
        unknown = [m for m in methods if m not in METHODS]
        if unknown:
            raise ValueError(f"unknown methods {unknown}; allowed: {list(METHODS)}")
        if isinstance(methods, list):
            methods = {m: seeds if isinstance(seeds, int) else len(seeds) for m in methods}
        extra = tuple(sorted((self.updates or {}).items()))
        return [RunSpec(self.benchmark, self.preset, m, s, extra) for m, n in methods.items()
                for s in range(1, n + 1)]


def run_grid(grid: Grid, runs_dir: str | Path = "runs", publish_dir: str | Path | None = None,
             train: bool = True, options: SweepOptions | None = None) -> list[Record]:
    """Make sure every (method, seed) of ``grid`` has a COMPLETED record; returns the records.

    A run already COMPLETED under ``publish_dir`` or ``runs_dir`` (the store) is skipped; the
    others run as Ray tasks (:func:`sweep`: local unless ``options`` or ``RAY_ADDRESS`` names
    a cluster), each run that completes is published to ``publish_dir`` at once. Failed runs
    (after ``options.retries``) raise, naming each run and its error, once the other runs are
    done; Ctrl-C raises KeyboardInterrupt once every run is stopped and resumable.
    ``train=False`` only loads the records, and raises if one is missing.
    """
    specs = grid.specs()
    if not train:
        recs = [found(s, runs_dir, publish_dir) for s in specs]
        missing = [s for s, r in zip(specs, recs, strict=True) if r is None]
        if missing:
            raise FileNotFoundError(f"train=False but {len(missing)} runs have no record in "
                                    f"{runs_dir}: {[(s.method, s.seed) for s in missing]}")
        return recs
    result = sweep(specs, runs_dir, publish_dir, options)
    if result.interrupted:
        raise KeyboardInterrupt(result.summary())
    if result.exit_status:
        details = "\n".join(f"{specs[i]}: {why}" for i, why in result.errors.items())
        raise RuntimeError(f"{result.summary()}\n{details}")
    return result.records


def default_methods(preset: str) -> dict[str, int]:
    """Seeds per method: the method gets 3 (quick, paper), each reference at least 2."""
    if preset == "smoke":
        return {"kshot": 2, "score": 1, "none": 1, "oracle": 1, "random": 1}
    if preset == "quick":
        return {"kshot": 3, "score": 2, "none": 2, "oracle": 2, "random": 2}
    if preset == "long":  # context only gets 3: the paired question is method vs it
        return {"kshot": 3, "none": 3, "oracle": 2, "random": 2, "score": 1}
    if preset == "strong":  # the same, less random: it learns nothing, so long's records serve
        return {"kshot": 3, "none": 3, "oracle": 2, "score": 1}
    return {m: 3 for m in METHODS}


def _method_counts(words: list[str]) -> dict[str, int]:
    out = {}
    for w in words:
        name, _, n = w.partition("=")
        if name not in METHODS or not n.isdigit() or int(n) < 1:
            raise SystemExit(f"method {w!r} is not allowed; give NAME=SEEDS with NAME one of "
                             f"{list(METHODS)} and SEEDS >= 1")
        out[name] = int(n)
    return out


def _config_updates(words: list[str]) -> dict:
    out = {}
    for w in words:
        key, sep, text = w.partition("=")
        if not sep or not key.isidentifier():
            raise SystemExit(f"--set {w!r}: give KEY=VALUE, e.g. n_iterations=50")
        try:
            out[key] = ast.literal_eval(text)
        except (ValueError, SyntaxError):
            out[key] = text
    return out


def main(argv: list[str] | None = None) -> int:
    """The sweep command line; returns the exit status (0: every run has a COMPLETED record,
    1: some failed, 2: a published record is of another config (nothing ran), 130: stopped by
    Ctrl-C, every unfinished run resumable)."""
    # A shell's background job starts with SIGINT ignored, and Python then leaves it so:
    # restore it, so that Ctrl-C (or kill -INT) still stops the sweep cleanly.
    signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})
    # sacred: for the command line, not in Ray's workers
    from kshot_paper.config import PRESET_NAMES, PRESETS

    ap = argparse.ArgumentParser(prog="python -m kshot_paper.experiments",
                                 description="Train a benchmark's methods × seeds as Ray tasks: "
                                 "locally, or on the cluster at --address")
    ap.add_argument("methods", nargs="*", help="NAME=SEEDS, e.g. kshot=3 none=3 "
                    "(default: the preset's set)")
    ap.add_argument("--benchmark", required=True, choices=list(PRESETS))
    ap.add_argument("--preset", default="long", choices=list(PRESET_NAMES))
    ap.add_argument("--store", "--runs-dir", dest="store", help="the FileStorage folder of "
                    "the runs and their checkpoints, on a path every node sees "
                    "(default runs/<preset>/<benchmark>)")
    ap.add_argument("--publish-dir", help="where completed records are copied (default "
                    "records/<preset>/<benchmark> for long and strong, none otherwise)")
    ap.add_argument("--address", help="the Ray cluster to run on, HEAD:PORT as `ray start "
                    "--head` printed it (run the sweep on one of its nodes); default "
                    "RAY_ADDRESS, else a private Ray on this machine")
    ap.add_argument("--parallel", type=int, help="runs at a time without a cluster "
                    "(default: one per core)")
    ap.add_argument("--retries", type=int, default=2, help="retries of a failed or lost run, "
                    "each resuming from its last checkpoint (default 2)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="a config update for every run (repeatable)")
    ap.add_argument("--plan", action="store_true", help="say which runs are committed, "
                    "which resume from a checkpoint and which would start, and how long a "
                    "finished run of each method took; train nothing")
    args = ap.parse_args(argv)
    methods = _method_counts(args.methods) if args.methods else default_methods(args.preset)
    updates = tuple(sorted(_config_updates(args.set).items()))
    fixed = sorted(k for k, _ in updates if k in ("seed", "method", "benchmark", "preset"))
    if fixed:  # each spec sets these itself: one value for all would train one run N times
        ap.error(f"--set {fixed[0]}=... is not allowed: a sweep's runs take their benchmark "
                 "and preset from --benchmark/--preset and their method and seeds from "
                 "NAME=SEEDS (e.g. kshot=3 trains seeds 1, 2 and 3)")
    store = Path(args.store or Path("runs") / args.preset / args.benchmark)
    if args.preset not in PRESETS[args.benchmark]:
        ap.error(f"--preset {args.preset!r} is not allowed with --benchmark {args.benchmark!r}; "
                 f"its presets are {list(PRESETS[args.benchmark])}")
    publish_dir = args.publish_dir or (Path("records") / args.preset / args.benchmark
                                       if args.preset in ("long", "strong") else None)
    specs = [RunSpec(args.benchmark, args.preset, m, s, updates) for m, n in methods.items()
             for s in range(1, n + 1)]
    if args.plan:
        print(format_plan(plan(specs, store, publish_dir)))
        return 0
    try:
        result = sweep(specs, store, publish_dir, SweepOptions(
            address=args.address, parallel=args.parallel, retries=args.retries))
    except StaleRecordError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(result.summary())
    return result.exit_status


if __name__ == "__main__":  # run the importable module's main: Ray ships its functions by name
    from kshot_paper.experiments import main as _main

    sys.exit(_main())
