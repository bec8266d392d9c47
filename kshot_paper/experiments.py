"""Batches of training runs (method × seed) for the notebooks, two at a time on this machine.

Each run is ``python -m kshot_paper.train with <benchmark> <preset> ... -F <runs_dir>``, so
every run leaves a complete sacred record. A run whose config already has a COMPLETED record
under ``runs_dir`` is not repeated: re-running a notebook loads what exists and trains only
what is missing (``train=False`` never trains).
"""

from __future__ import annotations

import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from tqdm.auto import tqdm

from kshot_paper.records import Record, load_records

#: method name → (named configs, config updates) on top of ``<benchmark> <preset>``.
METHODS: dict[str, tuple[tuple[str, ...], dict]] = {
    "kshot": ((), {}),
    "score": ((), {"adaptation": "score"}),
    "none": ((), {"adaptation": "none"}),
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

    def argv(self, runs_dir: Path) -> list[str]:
        named, updates = METHODS[self.method]
        words = [f"{k}={v!r}" if isinstance(v, str) else f"{k}={v}"
                 for k, v in {**updates, **dict(self.updates)}.items()]
        return [sys.executable, "-m", "kshot_paper.train", "-l", "WARNING", "-F", str(runs_dir),
                "with", self.benchmark, self.preset, *named, f"seed={self.seed}",
                "progress=False", *words]


def existing(spec: RunSpec, runs_dir: Path) -> Record | None:
    found = load_records(runs_dir, status="COMPLETED", **spec.config_match())
    return found[-1] if found else None


def run_grid(benchmark: str, preset: str, methods: dict[str, int] | list[str],
             seeds: int | list[int] = 2, runs_dir: str | Path = "runs", parallel: int = 2,
             train: bool = True, updates: dict | None = None) -> list[Record]:
    """Make sure every (method, seed) has a COMPLETED record; returns the records.

    ``methods`` maps a method name of :data:`METHODS` to its number of seeds (or is a list of
    names, each with ``seeds`` seeds). Failed runs raise, naming the command and its log.
    """
    unknown = [m for m in methods if m not in METHODS]
    if unknown:
        raise ValueError(f"unknown methods {unknown}; allowed: {list(METHODS)}")
    if isinstance(methods, list):
        methods = {m: seeds if isinstance(seeds, int) else len(seeds) for m in methods}
    runs_dir = Path(runs_dir)
    runs_dir.mkdir(parents=True, exist_ok=True)
    extra = tuple(sorted((updates or {}).items()))
    specs = [RunSpec(benchmark, preset, m, s, extra) for m, n in methods.items()
             for s in range(1, n + 1)]
    todo = [s for s in specs if existing(s, runs_dir) is None]
    if todo and not train:
        raise FileNotFoundError(f"train=False but {len(todo)} runs have no record in {runs_dir}: "
                                f"{[(s.method, s.seed) for s in todo]}")
    bar = tqdm(total=len(todo), desc=f"{benchmark}/{preset} runs", unit="run")
    running: list[tuple[RunSpec, subprocess.Popen, Path]] = []
    logs = runs_dir / "logs"
    logs.mkdir(exist_ok=True)
    queue = list(todo)
    while queue or running:
        while queue and len(running) < parallel:
            spec = queue.pop(0)
            log = logs / f"{spec.benchmark}-{spec.method}-seed{spec.seed}.log"
            with open(log, "w") as fh:
                proc = subprocess.Popen(spec.argv(runs_dir), stdout=fh, stderr=subprocess.STDOUT)
            running.append((spec, proc, log))
        time.sleep(0.5)
        for item in list(running):
            spec, proc, log = item
            if proc.poll() is None:
                continue
            running.remove(item)
            bar.update(1)
            if proc.returncode != 0:
                for _, p, _ in running:
                    p.terminate()
                tail = log.read_text()[-2000:]
                raise RuntimeError(f"run {spec} failed (exit {proc.returncode}); log {log}:\n"
                                   f"{tail}")
    bar.close()
    return [existing(s, runs_dir) for s in specs]


def default_methods(preset: str) -> dict[str, int]:
    """Seeds per method: the method gets 3 (quick, paper), each reference at least 2."""
    if preset == "smoke":
        return {"kshot": 2, "score": 1, "none": 1, "oracle": 1, "random": 1}
    if preset == "quick":
        return {"kshot": 3, "score": 2, "none": 2, "oracle": 2, "random": 2}
    return {m: 3 for m in METHODS}
