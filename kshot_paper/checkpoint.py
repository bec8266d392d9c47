"""Atomic checkpoints of a run, and loading them back with clear errors."""

from __future__ import annotations

import os
import pickle
import tempfile
from pathlib import Path

import torch

CHECKPOINT_NAME = "checkpoint.pt"

# Config keys that may differ between a run and the run that resumes it.
RESUMABLE_DIFFERENCES = {"resume", "checkpoint_dir", "progress"}


class CheckpointError(RuntimeError):
    """A checkpoint is missing, unreadable or belongs to a different configuration."""


def save_checkpoint(directory: str | os.PathLike, state: dict) -> Path:
    """Write ``state`` to ``directory/checkpoint.pt`` atomically (write a temp file, then rename).

    A run killed mid-write leaves the previous checkpoint intact.
    """
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    final = directory / CHECKPOINT_NAME
    fd, tmp = tempfile.mkstemp(prefix=".checkpoint-", suffix=".tmp", dir=directory)
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(state, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, final)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return final


def checkpoint_path(run_dir_or_file: str | os.PathLike) -> Path:
    p = Path(run_dir_or_file)
    return p / CHECKPOINT_NAME if p.is_dir() else p


def load_checkpoint(run_dir_or_file: str | os.PathLike, config: dict | None = None) -> dict:
    """Load a checkpoint from a run directory (or the file itself); nothing is written.

    With ``config``, refuse a checkpoint whose run had a different configuration (other than
    :data:`RESUMABLE_DIFFERENCES`), naming the keys that differ.
    """
    path = checkpoint_path(run_dir_or_file)
    if not path.exists():
        raise CheckpointError(f"cannot resume: no checkpoint at {path}")
    try:
        state = torch.load(path, map_location="cpu", weights_only=False)
    except (pickle.UnpicklingError, EOFError, RuntimeError, OSError) as err:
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


def _norm(v):
    if isinstance(v, list | tuple):
        return tuple(_norm(x) for x in v)
    if isinstance(v, dict):
        return tuple(sorted((k, _norm(x)) for k, x in v.items()))
    return v
