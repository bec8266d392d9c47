"""Reading sacred run records back (config, metrics, run info, evaluation trajectories).

Every figure is drawn from these records alone, so a figure can be restyled without training.
A record is a FileStorageObserver run directory: ``config.json``, ``metrics.json``,
``run.json``, ``info.json`` and the ``eval_trajectories.json`` artifact. Nothing here reads
sacred's ``_sources`` copies or a checkpoint; :func:`publish` copies a run without them.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import tempfile
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import pandas as pd

from kshot_paper.rules import ADAPTATIONS

#: every method's names, in the tables' row order (key: config ``method``, ``adaptation``):
#: the label of figures and summaries, and the short one of the README's tables. The K-shot
#: rows are the adaptations' own (:data:`kshot_paper.rules.ADAPTATIONS`).
METHOD_NAMES: dict[tuple[str, str], tuple[str, str]] = {
    **{("kshot", name): (a.label, a.short) for name, a in ADAPTATIONS.items()},
    ("oracle", "none"): ("oracle (true task)", "oracle"),
    ("random", "none"): ("random", "random"),
}
METHOD_LABELS = {key: label for key, (label, _) in METHOD_NAMES.items()}
#: the results tables' row order: the method beside context only, then the other adaptation
#: and the references
TABLE_ORDER = (("kshot", "reparam"), ("kshot", "none"), ("kshot", "score"), ("oracle", "none"),
               ("random", "none"))


def table_rank(config: dict) -> int:
    """A run's place in :data:`TABLE_ORDER` (anything else after it)."""
    key = (config.get("method", "kshot"), config.get("adaptation", "reparam"))
    return TABLE_ORDER.index(key) if key in TABLE_ORDER else len(TABLE_ORDER)
SHORT_LABELS = {key: short for key, (_, short) in METHOD_NAMES.items()}


@dataclass
class Record:
    """One sacred run."""

    path: Path
    config: dict
    info: dict
    status: str
    metrics: pd.DataFrame  # columns: name, step, value
    trajectories: list[dict] | None
    #: MuJoCo: per-step measures of some evaluations, by env steps (kshot_paper.behaviour)
    behaviour: dict | None = None

    @property
    def run_id(self) -> str:
        return self.path.name

    @property
    def label(self) -> str:
        return method_label(self.config)

    def metric(self, name: str) -> pd.DataFrame:
        return self.metrics[self.metrics.name == name][["step", "value"]].reset_index(drop=True)


def method_label(config: dict) -> str:
    key = (config.get("method", "kshot"), config.get("adaptation", "reparam"))
    label = METHOD_LABELS.get(key, f"{key[0]}/{key[1]}")
    if key == ("kshot", "reparam") and config.get("outer_estimator") == "reinforce":
        label += ", REINFORCE outer"
    beta = off_preset_step_size(config)
    if beta is not None:
        label += f", β = {beta:g}"
    return label


def takes_a_step(config: dict) -> bool:
    """Whether a run's adaptation takes a gradient step (it has a step size)."""
    adaptation = ADAPTATIONS.get(config.get("adaptation", "reparam"))
    return adaptation is not None and adaptation.step_size_key is not None


def off_preset_step_size(config: dict) -> float | None:
    """An adapting run's ``inner_lr`` when it is not the one its preset gives that adaptation
    now (a run kept from before a preset changed), else None."""
    if not takes_a_step(config) or config.get("preset") is None or "inner_lr" not in config:
        return None
    from kshot_paper.config import preset_inner_lr

    want = preset_inner_lr(config.get("benchmark"), config["preset"], config["adaptation"])
    return None if config["inner_lr"] == want else config["inner_lr"]


def by_step_size(records: list[Record]) -> dict[float | None, list[Record]]:
    """``records`` grouped by :func:`off_preset_step_size` (key None: at the preset's own step
    size), so that runs of different step sizes are never pooled."""
    groups: dict[float | None, list[Record]] = {}
    for rec in records:
        groups.setdefault(off_preset_step_size(rec.config), []).append(rec)
    return groups


#: the status of a run folder whose JSON is cut short: sacred rewrites ``run.json`` and
#: ``metrics.json`` in place at every heartbeat, so a run killed mid-write (SIGKILL, a lost
#: node) can leave either of them empty or truncated.
BROKEN = "BROKEN"


def _read_json(path: Path, strict: bool):
    """``path`` parsed, or None when it is absent; unreadable JSON raises ValueError naming
    the file when ``strict``, else gives the sentinel ``BROKEN``."""
    if not path.exists():
        return None
    if not path.is_file():
        raise MalformedRecordError(f"{path} is not a file")
    try:
        return json.loads(path.read_text())
    except ValueError as err:
        if strict:
            raise ValueError(f"{path} is not valid JSON ({err}): the run was probably killed "
                             f"while sacred rewrote it; its checkpoint, if any, still resumes "
                             f"it") from err
        return BROKEN


class MalformedRecordError(ValueError):
    """A record's file parses but does not hold what sacred writes (the wrong JSON type,
    unequal steps and values, a folder where a file belongs)."""


class SkippedRecordWarning(UserWarning):
    """:func:`load_records` left out a malformed record, named in the message."""


def _check_shapes(run_dir: Path, config, run, info, metrics) -> None:
    """Raise :class:`MalformedRecordError` naming the file whose content is not a record's."""
    for name, value in (("config.json", config), ("run.json", run), ("info.json", info),
                        ("metrics.json", metrics)):
        if value is not None and value is not BROKEN and not isinstance(value, dict):
            raise MalformedRecordError(f"{run_dir / name} holds a JSON {type(value).__name__}"
                                       " where a record has an object")
    for key, m in (metrics if isinstance(metrics, dict) else {}).items():
        ok = (isinstance(m, dict) and isinstance(m.get("steps"), list)
              and isinstance(m.get("values"), list) and len(m["steps"]) == len(m["values"]))
        if not ok:
            raise MalformedRecordError(f"{run_dir / 'metrics.json'}: metric {key!r} does not "
                                       "hold equally long lists 'steps' and 'values'")
    for source in (info, (run or {}).get("info") if isinstance(run, dict) else None):
        if isinstance(source, dict) and not isinstance(source.get("final_eval", {}), dict):
            raise MalformedRecordError(f"{run_dir}: final_eval is a "
                                       f"{type(source['final_eval']).__name__}, not an object")


#: a published record's checksums, in ``sha256sum`` format (``sha256sum -c SHA256SUMS`` in
#: the folder checks it by hand); written last by :func:`publish` and :func:`reseal`.
CHECKSUMS = "SHA256SUMS"


class CorruptRecordError(MalformedRecordError):
    """A published record's file does not match the checksum written with it (overwritten,
    cut short, missing, or added without a new checksum)."""


def _digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _checksum_text(run_dir: Path) -> bytes:
    names = [n for n in RECORD_FILES if (run_dir / n).is_file()]
    return "".join(f"{_digest(run_dir / n)}  {n}\n" for n in names).encode()


def verify_checksums(run_dir: str | Path, changed: tuple[str, ...] = ()) -> None:
    """Refuse by name a record whose files do not match its :data:`CHECKSUMS`
    (:class:`CorruptRecordError`); the files named in ``changed`` are not checked. A record
    without checksums (the runs folder's sacred copy, a record published before them) is
    taken as it is."""
    run_dir = Path(run_dir)
    sums = run_dir / CHECKSUMS
    if not sums.exists():
        return
    try:
        listed = {}
        for line in sums.read_text().splitlines():
            digest, name = line.split("  ", 1)
            if len(digest) != 64 or name not in RECORD_FILES:
                raise ValueError(line)
            listed[name] = digest
    except (ValueError, UnicodeDecodeError) as err:
        raise CorruptRecordError(f"{sums} is corrupt (not a list of sha256 sums of record "
                                 f"files: {str(err)[:60]!r})") from err
    for name in RECORD_FILES:
        path = run_dir / name
        if name in changed:
            continue
        if name in listed and not path.is_file():
            raise CorruptRecordError(f"{path} is missing: {CHECKSUMS} lists it")
        if name not in listed and path.exists():
            raise CorruptRecordError(f"{path} is not covered by {CHECKSUMS} (added after "
                                     "the record was published, without a new checksum)")
        if name in listed and _digest(path) != listed[name]:
            raise CorruptRecordError(f"{path} is corrupt: its bytes do not match its "
                                     f"checksum in {sums} (one of the two was changed)")


def reseal(record_dir: str | Path, changed: str) -> Path | None:
    """Write a published record's :data:`CHECKSUMS` anew after a tool rewrote its file
    ``changed`` on purpose (:func:`kshot_paper.behaviour.add_to_record`). Every other file is
    checked first, so corruption is never sealed in; a record without checksums stays
    without (None)."""
    record_dir = Path(record_dir)
    if not (record_dir / CHECKSUMS).exists():
        return None
    verify_checksums(record_dir, changed=(changed,))
    sums = record_dir / CHECKSUMS
    tmp = sums.with_name(f".{CHECKSUMS}.tmp")
    _write_synced(tmp, _checksum_text(record_dir))
    tmp.replace(sums)
    return sums


def load_record(run_dir: str | Path, strict: bool = True) -> Record:
    """Load one run directory; raises FileNotFoundError naming the missing file.

    A truncated ``run.json``, ``info.json``, ``metrics.json`` or trajectories file raises
    ValueError naming it; with ``strict=False`` the run is returned instead with status
    :data:`BROKEN` and whatever could be read (an unreadable ``config.json`` always raises:
    without it the run cannot be matched to anything). A published record whose bytes do not
    match its :data:`CHECKSUMS` raises :class:`CorruptRecordError` naming the file."""
    run_dir = Path(run_dir)
    for name in ("config.json", "run.json"):
        if not (run_dir / name).exists():
            raise FileNotFoundError(f"{run_dir} is not a sacred run record: no {name}")
    verify_checksums(run_dir)
    config = _read_json(run_dir / "config.json", strict=True)
    run = _read_json(run_dir / "run.json", strict)
    # FileStorageObserver keeps run.info apart from run.json
    info = _read_json(run_dir / "info.json", strict)
    metrics = _read_json(run_dir / "metrics.json", strict)
    trajectories = _read_json(run_dir / "eval_trajectories.json", strict)
    measures = _read_json(run_dir / "behaviour.json", strict)
    _check_shapes(run_dir, config, run, info, metrics)
    if measures not in (None, BROKEN) and not isinstance(measures, dict):
        raise MalformedRecordError(f"{run_dir / 'behaviour.json'} holds a JSON "
                                   f"{type(measures).__name__} where a record has an object")
    broken = any(v is BROKEN for v in (run, info, metrics, trajectories, measures))
    run = run if isinstance(run, dict) else {}
    # sacred writes metrics.json before it marks a run COMPLETED: without it the copy was cut
    broken = broken or (run.get("status") == "COMPLETED" and metrics is None)
    if info is None:
        info = run.get("info", {})
    info = info if isinstance(info, dict) else {}
    rows = []
    for name, m in (metrics if isinstance(metrics, dict) else {}).items():
        rows += [(name, s, v) for s, v in zip(m["steps"], m["values"], strict=True)]
    return Record(run_dir, config, info, BROKEN if broken else run.get("status", "UNKNOWN"),
                  pd.DataFrame(rows, columns=["name", "step", "value"]),
                  None if trajectories is BROKEN else trajectories,
                  None if measures is BROKEN else measures)


#: what :func:`load_record` reads (``cout.txt`` is kept for the reader).
RECORD_FILES = ("config.json", "run.json", "info.json", "metrics.json", "cout.txt",
                "eval_trajectories.json", "behaviour.json")


def publish(run_dir: str | Path, dest: str | Path, trajectories: bool = True) -> Path:
    """Copy one run record to ``dest`` for committing: the files of :data:`RECORD_FILES` only,
    without sacred's ``_sources`` copies (``info.json`` names the commit) or the checkpoint, and
    with every absolute path of this machine cut to its last part (a run folder's name);
    ``trajectories=False`` also leaves out ``eval_trajectories.json`` (no MuJoCo figure or table
    reads it).

    The copy's :data:`CHECKSUMS` are written last, after every file is flushed, and checked
    whenever the record is read. It is written into a hidden sibling folder and renamed to
    ``dest`` in one step, so a
    full disk or a kill midway leaves no record at ``dest`` (the hidden folder a killed copy
    leaves is removed by the next publish, and :func:`load_records` never reads one). Refuses
    a ``dest`` that holds a complete record; an incomplete one (cut by a publish of older code)
    is moved aside to a hidden ``.<name>.unfinished-<time>`` folder, not deleted."""
    src, dest = Path(run_dir), Path(dest)
    load_record(src)  # a sacred record, or FileNotFoundError naming what is missing
    if dest.exists() and any(dest.iterdir()):
        if _complete(dest):
            raise FileExistsError(f"{dest} is not empty: nothing copied")
        dest.rename(dest.with_name(f".{dest.name}.unfinished-{time.strftime('%Y%m%dT%H%M%S')}"))
    dest.parent.mkdir(parents=True, exist_ok=True)
    for stale in dest.parent.glob(f".{dest.name}.publishing-*"):
        shutil.rmtree(stale, ignore_errors=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{dest.name}.publishing-", dir=dest.parent))
    try:
        for name in RECORD_FILES:
            if not (src / name).exists() or (not trajectories
                                             and name == "eval_trajectories.json"):
                continue
            if name in ("config.json", "info.json", "run.json"):
                data = _without_machine_paths(json.loads((src / name).read_text()))
                if name == "run.json":  # the sources keep their names and md5s
                    data.get("experiment", {}).pop("base_dir", None)
                    data["artifacts"] = [a for a in data.get("artifacts", [])
                                         if a in RECORD_FILES and (src / a).exists()
                                         and (trajectories or a != "eval_trajectories.json")]
                _write_synced(tmp / name, json.dumps(data, indent=2, sort_keys=True).encode())
            else:
                shutil.copy2(src / name, tmp / name)
                _write_synced(tmp / name, None)
        _write_synced(tmp / CHECKSUMS, _checksum_text(tmp))  # last: it seals what is there
        tmp.chmod(0o755)  # mkdtemp's 0o700 would follow the folder into the repository
        if dest.exists():
            dest.rmdir()  # empty: checked above
        os.rename(tmp, dest)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return dest


def _write_synced(path: Path, data: bytes | None) -> None:
    """Write ``data`` to ``path`` (None: keep what is there) and flush it to the disk."""
    with open(path, "r+b" if data is None else "wb") as f:
        if data is not None:
            f.write(data)
        f.flush()
        os.fsync(f.fileno())


def _complete(run_dir: Path) -> bool:
    try:
        rec = load_record(run_dir, strict=False)
    except (FileNotFoundError, ValueError):
        return False
    return rec.status not in (BROKEN, "UNKNOWN")


_ABSOLUTE_PATH = re.compile(r"(?<![\w.])/(?:[^\s'\"/]+/)+([^\s'\"/]+)")


def _without_machine_paths(value):
    """Every absolute path in a record's JSON (the runs folder, a resumed run's folder)
    becomes its last part: the run folder's name, which is what a reader can resolve."""
    if isinstance(value, dict):
        return {k: _without_machine_paths(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_without_machine_paths(v) for v in value]
    if isinstance(value, str):
        return _ABSOLUTE_PATH.sub(r"\1", value)
    return value


def load_records(root: str | Path, status: str | None = "COMPLETED", **match) -> list[Record]:
    """All runs under ``root`` (searched recursively) whose config matches ``match``.

    A run folder with truncated JSON (killed mid-write) is read with status :data:`BROKEN`:
    listed with ``status=None``, never taken for a COMPLETED run. A malformed one (see
    :class:`MalformedRecordError`) is left out with a :class:`SkippedRecordWarning` naming it,
    so one bad folder does not stop a table of the whole tree."""
    out = []
    for cfg_path in sorted(Path(root).rglob("config.json")):
        # a hidden folder is a publish in progress (or killed), or a record moved aside
        hidden = any(p.startswith(".") for p in cfg_path.relative_to(root).parts[:-1])
        if hidden or not (cfg_path.parent / "run.json").exists():
            continue
        try:
            rec = load_record(cfg_path.parent, strict=False)
        except (ValueError, OSError) as err:  # a malformed or unreadable config.json too
            warnings.warn(f"skipped {cfg_path.parent}: {err}", SkippedRecordWarning,
                          stacklevel=2)
            continue
        if status is not None and rec.status != status:
            continue
        if matches(rec.config, **match):
            out.append(rec)
    return out


class DuplicateRecordsWarning(UserWarning):
    """Two or more COMPLETED records of one config (a run resumed twice, say) were counted
    once."""


def unique_configs(recs: list[Record]) -> list[Record]:
    """``recs`` with one record per config (the first, in the given order): a table counts a
    seed once however many records it has. The keys a resume may change (``resume``,
    ``checkpoint_dir``, ...) are not part of the config here. Warns naming what it drops."""
    from kshot_paper.checkpoint import RESUMABLE_DIFFERENCES, _norm

    seen: dict[tuple, Record] = {}
    dropped: list[str] = []
    for rec in recs:
        key = _norm({k: v for k, v in rec.config.items() if k not in RESUMABLE_DIFFERENCES})
        if key in seen:
            dropped.append(f"{rec.path} (the config of {seen[key].path})")
        else:
            seen[key] = rec
    if dropped:
        warnings.warn(f"{len(dropped)} duplicate record(s) counted once: " + "; ".join(dropped),
                      DuplicateRecordsWarning, stacklevel=2)
    return list(seen.values())


def matches(config: dict, **match) -> bool:
    """Whether ``config`` holds every ``key=value`` of ``match`` (the filter of
    :func:`load_records`)."""
    return all(config.get(k) == v for k, v in match.items())


def curves(records: list[Record], name: str = "test/return", align: bool = False) -> pd.DataFrame:
    """Long frame for seaborn: env_steps, value, seed, method, benchmark, run_id, evaluation.

    ``evaluation`` counts a run's logged values (0, 1, ...). With ``align`` the k-th
    evaluations of one method's seeds share one x: the mean of their env_steps. That matters
    on Ant, whose early terminations make every seed's step counts differ (unaligned, no two
    seeds share an x and the mean ± std band cannot form); where the seeds' steps agree
    (nav2d, HalfCheetah) it changes nothing.
    """
    frames = []
    for rec in records:
        df = rec.metric(name).rename(columns={"step": "env_steps"})
        df["evaluation"] = range(len(df))
        df["seed"] = rec.config.get("seed")
        df["method"] = rec.label
        df["benchmark"] = rec.config.get("benchmark")
        df["run_id"] = rec.run_id
        frames.append(df)
    if not frames:
        return pd.DataFrame(columns=["env_steps", "value", "seed", "method", "benchmark",
                                     "run_id", "evaluation"])
    df = pd.concat(frames, ignore_index=True)
    if align:
        df["env_steps"] = df.groupby(["method", "evaluation"]).env_steps.transform("mean")
    return df


def final_table(records: list[Record]) -> pd.DataFrame:
    """Final test return per method: mean ± std over seeds, with budgets."""
    rows = []
    for rec in records:
        rows.append({"benchmark": rec.config.get("benchmark"), "method": rec.label,
                     "seed": rec.config.get("seed"),
                     "test_return": rec.info.get("final_eval", {}).get("test/return"),
                     "adaptation_steps_per_task": rec.info.get("adaptation_steps_per_task"),
                     "env_steps": rec.info.get("env_steps")})
    df = pd.DataFrame(rows)
    if df.empty:
        return df
    return (df.groupby(["benchmark", "method"])
              .agg(mean=("test_return", "mean"), std=("test_return", "std"),
                   seeds=("seed", "count"),
                   adaptation_steps_per_task=("adaptation_steps_per_task", "first"),
                   env_steps=("env_steps", "first"))
              .reset_index())


#: a RUNNING record whose heartbeat (sacred's, every 10 s) is older than this is dead
DEAD_AFTER_S = 120.0


def shown_status(rec: Record, now=None) -> str:
    """``rec.status``, except that a RUNNING record whose process is gone (no heartbeat for
    :data:`DEAD_AFTER_S`: killed by SIGKILL or a lost node) says so."""
    from datetime import UTC, datetime

    if rec.status != "RUNNING":
        return rec.status
    try:
        beat = json.loads((rec.path / "run.json").read_text()).get("heartbeat")
        last = datetime.fromisoformat(beat).replace(tzinfo=UTC)
    except (OSError, ValueError, TypeError):
        return rec.status
    age = ((now or datetime.now(UTC)) - last).total_seconds()
    if age <= DEAD_AFTER_S:
        return rec.status
    return f"RUNNING, dead (no heartbeat for {age / 60:.0f} min)"


def summarize(root: str | Path) -> pd.DataFrame:
    """One row per run under ``root``: id, status (a dead RUNNING run said as such),
    benchmark, method, seed, final test return, its unadapted twin, and the environment
    steps."""
    rows = []
    for rec in load_records(root, status=None):
        fe = rec.info.get("final_eval", {})
        last = rec.metric("test/return")
        rows.append({"run": str(rec.path.relative_to(root)), "status": shown_status(rec),
                     "benchmark": rec.config.get("benchmark"), "method": rec.label,
                     "seed": rec.config.get("seed"),
                     "test_return": fe.get("test/return", last.value.iloc[-1] if len(last)
                                           else None),
                     "unadapted": fe.get("test/return_unadapted"),
                     "env_steps": rec.info.get("env_steps")})
    return pd.DataFrame(rows)


def markdown(df: pd.DataFrame, floats: str = "{:.2f}") -> str:
    """A DataFrame as a GitHub markdown table (no extra dependency)."""
    def fmt(v):
        return floats.format(v) if isinstance(v, float) else str(v)
    head = "| " + " | ".join(map(str, df.columns)) + " |"
    rule = "| " + " | ".join("---" for _ in df.columns) + " |"
    rows = ["| " + " | ".join(fmt(v) for v in row) + " |" for row in df.itertuples(index=False)]
    return "\n".join([head, rule, *rows])


def main(argv: list[str] | None = None) -> int:
    """``python -m kshot_paper.records [FOLDER]``: one line per run under FOLDER (default
    ``runs``). Exits 2 with a message on stderr when FOLDER does not exist or holds no record."""
    import argparse

    ap = argparse.ArgumentParser(prog="python -m kshot_paper.records",
                                 description="One line per sacred run record under FOLDER.")
    ap.add_argument("folder", nargs="?", default="runs")
    args = ap.parse_args(argv)
    root = Path(args.folder)
    if not root.is_dir():
        ap.error(f"{root} is not a folder")
    df = summarize(root)
    if df.empty:
        ap.error(f"no sacred run record (config.json with run.json) under {root}")
    pd.set_option("display.width", 200)
    print(df.to_string(index=False))
    return 0


if __name__ == "__main__":  # python -m kshot_paper.records runs/
    raise SystemExit(main())
