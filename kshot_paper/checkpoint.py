"""Atomic checkpoints of a run, and loading them back with clear errors.

torch is imported where it is used: a sweep's Ray workers import this module for
:data:`CHECKPOINT_NAME` alone, and stay small (torch would add seconds and hundreds of MB).
"""

from __future__ import annotations

import errno
import fcntl
import hashlib
import io
import os
import pickle
import socket
import tempfile
import time
from pathlib import Path

CHECKPOINT_NAME = "checkpoint.pt"
LOCK_NAME = ".writer.lock"  # held by the run that writes a folder's checkpoints
# Written last, after the checkpoint's bytes: the SHA-256 of everything before it.
_TRAILER_HEAD = b"\nkshot-paper sha256 "
_TRAILER_LEN = len(_TRAILER_HEAD) + 64 + 1
_ZIP_END = b"PK\x05\x06"  # a torch.save file (a zip) of the code before the checksum

TEMP_PATTERN = ".checkpoint-*.tmp"  # what a write in progress is called
# Tests only: pause inside the write of save number N ("N:marker", the marker file written
# when paused), so that a test can signal the process mid-write.
PAUSE_ENV = "KSHOT_PAPER_TEST_PAUSE_IN_CHECKPOINT_WRITE"
_saves = 0

# Config keys that may differ between a run and the run that resumes it.
# (a run saved on one device resumes on another: the checkpoint loads onto the CPU first)
RESUMABLE_DIFFERENCES = {"resume", "checkpoint_dir", "progress", "device"}


class CheckpointError(RuntimeError):
    """A checkpoint is missing, unreadable or belongs to a different configuration."""


def save_checkpoint(directory: str | os.PathLike, state: dict) -> Path:
    """Write ``state`` to ``directory/checkpoint.pt`` atomically (write a temp file, then rename).

    A run killed mid-write leaves the previous checkpoint intact; the temp file a killed write
    leaves behind is removed here, at the next save (or at a resume: :func:`remove_stale_temps`).
    A state holding a non-finite float tensor or array is refused before anything is written.
    The file ends with the SHA-256 of its bytes, which :func:`load_checkpoint` verifies.
    """
    global _saves
    bad = non_finite_entries(state)
    if bad:
        raise CheckpointError(f"refusing to write a checkpoint holding non-finite values "
                              f"(in {', '.join(bad[:3])}{', ...' if len(bad) > 3 else ''})")
    import torch  # imported here: a sweep's worker imports this module without it

    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    remove_stale_temps(directory)
    final = directory / CHECKPOINT_NAME
    fd, tmp = tempfile.mkstemp(prefix=".checkpoint-", suffix=".tmp", dir=directory)
    _saves += 1
    try:
        with os.fdopen(fd, "w+b") as f:
            torch.save(state, f)
            _pause_for_tests(_saves)
            f.flush()
            f.seek(0)
            digest = hashlib.file_digest(f, "sha256").hexdigest()
            f.seek(0, os.SEEK_END)
            f.write(_TRAILER_HEAD + digest.encode() + b"\n")
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, final)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return final


class CheckpointLock:
    """An exclusive ``flock`` on ``<directory>/.writer.lock``, held while a run writes the
    folder's checkpoints: a second run given the same folder (another seed, or a resume while
    its source still writes) is refused before any work, naming who holds it, instead of the
    two deleting each other's temp files and overwriting each other's checkpoint. The kernel
    releases the lock when its process dies, however it dies."""

    def __init__(self, directory: str | os.PathLike):
        self.directory = Path(directory)
        self.path = self.directory / LOCK_NAME
        self.fd: int | None = None

    def __enter__(self) -> CheckpointLock:
        self.directory.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as err:
            os.close(fd)
            if err.errno not in (errno.EAGAIN, errno.EACCES):
                raise
            holder = self.path.read_text().strip() or "another process"
            raise CheckpointError(
                f"checkpoint folder {self.directory} is in use by another run ({holder}); "
                "give each run its own checkpoint_dir, or resume once that run has ended"
            ) from None
        os.ftruncate(fd, 0)
        os.write(fd, f"pid {os.getpid()} on {socket.gethostname()}".encode())
        self.fd = fd
        return self

    def __exit__(self, *exc) -> None:
        if self.fd is not None:
            fcntl.flock(self.fd, fcntl.LOCK_UN)
            os.close(self.fd)
            self.fd = None


def remove_stale_temps(directory: str | os.PathLike) -> list[Path]:
    """Remove the temp files of writes that never finished (a run killed mid-write)."""
    stale = sorted(Path(directory).glob(TEMP_PATTERN))
    for p in stale:
        p.unlink(missing_ok=True)
    return stale


def non_finite_entries(state, prefix: str = "") -> list[str]:
    """Paths (``a/b/c``) of the float tensors and arrays in ``state`` holding NaN or inf."""
    import numpy as np  # imported here: a sweep's worker imports this module without them
    import torch

    if isinstance(state, torch.Tensor):
        bad = state.is_floating_point() and not bool(torch.isfinite(state).all())
        return [prefix] if bad else []
    if isinstance(state, np.ndarray):
        bad = np.issubdtype(state.dtype, np.floating) and not np.isfinite(state).all()
        return [prefix] if bad else []
    if isinstance(state, dict):
        items = state.items()
    elif isinstance(state, list | tuple):
        if all(isinstance(v, int | float | str) for v in state):  # metric rows, RNG states
            return []
        items = enumerate(state)
    else:
        return []
    return [p for k, v in items for p in non_finite_entries(v, f"{prefix}/{k}".lstrip("/"))]


def _pause_for_tests(save_number: int) -> None:
    spec = os.environ.get(PAUSE_ENV)
    if not spec:
        return
    number, marker = spec.split(":", 1)
    if int(number) == save_number:
        Path(marker).write_text(str(os.getpid()))
        time.sleep(120)  # until the test's signal arrives


def checkpoint_path(run_dir_or_file: str | os.PathLike) -> Path:
    p = Path(run_dir_or_file)
    return p / CHECKPOINT_NAME if p.is_dir() else p


def load_checkpoint(run_dir_or_file: str | os.PathLike, config: dict | None = None) -> dict:
    """Load a checkpoint from a run directory (or the file itself); nothing is written.

    With ``config``, refuse a checkpoint whose run had a different configuration (other than
    :data:`RESUMABLE_DIFFERENCES`), naming the keys that differ.
    """
    import torch

    path = checkpoint_path(run_dir_or_file)
    if not path.exists():
        raise CheckpointError(f"cannot resume: no checkpoint at {path}")
    payload = verified_bytes(path)
    try:
        state = torch.load(io.BytesIO(payload), map_location="cpu", weights_only=False)
    except (pickle.UnpicklingError, EOFError, RuntimeError, OSError, UnicodeDecodeError,
            KeyError, ValueError) as err:
        raise CheckpointError(f"cannot resume: checkpoint {path} is corrupt ({err})") from err
    if not isinstance(state, dict) or "trainer" not in state or "config" not in state:
        raise CheckpointError(f"cannot resume: {path} is not a kshot_paper checkpoint")
    if config is not None:
        old = state["config"]
        keys = (set(old) | set(config)) - RESUMABLE_DIFFERENCES
        differ = sorted(k for k in keys if _norm(old.get(k)) != _norm(config.get(k)))
        if differ:
            details = ", ".join(f"{k}: {old.get(k)!r} -> {config.get(k)!r}" for k in differ)
            raise CheckpointError(f"cannot resume {path}: config differs ({details})")
    return state


#: config keys a loaded trainer may change: they size no network and no buffer of the run
EVALUATION_OVERRIDES = {"n_eval_tasks"}


def load_trainer(run_dir_or_file: str | os.PathLike, config: dict | None = None, **overrides):
    """The trainer of a checkpoint, on the CPU, ready to evaluate; nothing is written.

    ``config`` is checked as in :func:`load_checkpoint` (a record's config: refused when it
    differs). ``overrides`` replace keys of :data:`EVALUATION_OVERRIDES` only."""
    from kshot_paper.trainer import KShotTrainer

    bad = sorted(set(overrides) - EVALUATION_OVERRIDES)
    if bad:
        raise ValueError(f"a loaded trainer may change only {sorted(EVALUATION_OVERRIDES)}, "
                         f"got {bad}")
    state = load_checkpoint(run_dir_or_file, config)
    cfg = {**state["config"], **overrides, "resume": None, "checkpoint_dir": None,
           "progress": False, "device": "cpu"}
    trainer = KShotTrainer(cfg)
    trainer.load_state_dict(state["trainer"])
    return trainer


def verified_bytes(path: Path) -> bytes:
    """The checkpoint's bytes without its checksum trailer, refusing by name a file whose
    bytes do not match it. A file from before the checksum (a bare zip) is taken as it is."""
    try:
        data = Path(path).read_bytes()
    except OSError as err:
        raise CheckpointError(f"cannot resume: checkpoint {path} is unreadable ({err})") from err
    trailer = data[-_TRAILER_LEN:]
    if trailer.startswith(_TRAILER_HEAD) and trailer.endswith(b"\n"):
        payload, digest = data[:-_TRAILER_LEN], trailer[len(_TRAILER_HEAD):-1].decode("ascii",
                                                                                    "replace")
        if hashlib.sha256(payload).hexdigest() != digest:
            raise CheckpointError(f"cannot resume: checkpoint {path} is corrupt (its bytes do "
                                  "not match the checksum written with it)")
        return payload
    if data[-22:-18] == _ZIP_END:  # written before checkpoints carried a checksum
        return data
    raise CheckpointError(f"cannot resume: checkpoint {path} is corrupt (no checksum at its "
                          "end: the file was cut short or overwritten)")


def _norm(v):
    if isinstance(v, list | tuple):
        return tuple(_norm(x) for x in v)
    if isinstance(v, dict):
        return tuple(sorted((k, _norm(x)) for k, x in v.items()))
    return v
