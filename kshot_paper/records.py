"""Reading sacred run records back (config, metrics, run info, evaluation trajectories).

Every figure is drawn from these records alone, so a figure can be restyled without training.
A record is a FileStorageObserver run directory: ``config.json``, ``metrics.json``,
``run.json``, ``info.json`` and the ``eval_trajectories.json`` artifact.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import pandas as pd

METHOD_LABELS = {
    ("kshot", "reparam"): "K-shot (reparam, eq. 17)",
    ("kshot", "score"): "score function (eq. 12)",
    ("kshot", "none"): "context only (no adaptation)",
    ("oracle", "none"): "oracle (true task)",
    ("random", "none"): "random",
}


@dataclass
class Record:
    """One sacred run."""

    path: Path
    config: dict
    info: dict
    status: str
    metrics: pd.DataFrame  # columns: name, step, value
    trajectories: list[dict] | None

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
    return label


def load_record(run_dir: str | Path) -> Record:
    """Load one run directory; raises FileNotFoundError naming the missing file."""
    run_dir = Path(run_dir)
    for name in ("config.json", "run.json"):
        if not (run_dir / name).exists():
            raise FileNotFoundError(f"{run_dir} is not a sacred run record: no {name}")
    config = json.loads((run_dir / "config.json").read_text())
    run = json.loads((run_dir / "run.json").read_text())
    info_path = run_dir / "info.json"  # FileStorageObserver keeps run.info apart from run.json
    info = json.loads(info_path.read_text()) if info_path.exists() else run.get("info", {})
    rows = []
    metrics_path = run_dir / "metrics.json"
    if metrics_path.exists():
        for name, m in json.loads(metrics_path.read_text()).items():
            rows += [(name, s, v) for s, v in zip(m["steps"], m["values"], strict=True)]
    traj_path = run_dir / "eval_trajectories.json"
    trajectories = json.loads(traj_path.read_text()) if traj_path.exists() else None
    return Record(run_dir, config, info, run.get("status", "UNKNOWN"),
                  pd.DataFrame(rows, columns=["name", "step", "value"]), trajectories)


def load_records(root: str | Path, status: str | None = "COMPLETED", **match) -> list[Record]:
    """All runs under ``root`` (searched recursively) whose config matches ``match``."""
    out = []
    for cfg_path in sorted(Path(root).rglob("config.json")):
        if not (cfg_path.parent / "run.json").exists():
            continue
        rec = load_record(cfg_path.parent)
        if status is not None and rec.status != status:
            continue
        if all(rec.config.get(k) == v for k, v in match.items()):
            out.append(rec)
    return out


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


def summarize(root: str | Path) -> pd.DataFrame:
    """One row per run under ``root``: id, status, benchmark, method, seed, final test return,
    its unadapted twin, and the environment steps."""
    rows = []
    for rec in load_records(root, status=None):
        fe = rec.info.get("final_eval", {})
        last = rec.metric("test/return")
        rows.append({"run": str(rec.path.relative_to(root)), "status": rec.status,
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


if __name__ == "__main__":  # python -m kshot_paper.records runs/
    import sys

    pd.set_option("display.width", 200)
    print(summarize(sys.argv[1] if len(sys.argv) > 1 else "runs").to_string(index=False))
