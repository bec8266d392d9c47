"""What the K trials and the test episode do on MuJoCo, per step, as compact arrays.

The evaluation's trajectories hold whole observations (megabytes, left out of published MuJoCo
records). From them this module keeps, per evaluation task and episode (the K trials, then the
test episode with θ′): the torso's x-velocity at every step and, for Ant, the torso's height and
heading. They are stored as float16 arrays in base64 (a few kB an evaluation) in each run's
``behaviour.json``, at the final evaluation and at the first evaluation at or past each of
:data:`MILESTONES` env steps.

HalfCheetah: the velocity is the one its reward pays, the torso's x displacement over the
step divided by dt (the observation's last three entries are the torso's position). Ant: the
observation has no x position, so the velocity is the simulator's at the end of the step
(``qvel[0]``, observation entry 13); the height is ``qpos[2]`` (entry 0) and the heading the
yaw of the torso's quaternion (entries 1–4), in radians.
"""

from __future__ import annotations

import argparse
import base64
import json
import sys
from pathlib import Path

import numpy as np

MILESTONES = (100_000, 300_000, 500_000)
BENCHMARKS = ("cheetah_dir", "cheetah_vel", "ant_dir")
#: the per-step measures each robot's episodes give (see :func:`episode_measures`)
CHEETAH_MEASURES = ("x_velocity",)
ANT_MEASURES = ("x_velocity", "torso_height", "heading")
DT = 0.05  # seconds per env step on both robots (frame skip × timestep)
#: the measures that cannot leave a range (fractions, a correlation), for their intervals
BOUNDS = {"trial_sign": (0.0, 1.0), "test_sign": (0.0, 1.0), "trial_corr": (-1.0, 1.0),
          "trial_full": (0.0, 1.0), "test_full": (0.0, 1.0)}
EARLY_STEPS = 20  # the start of an episode (1 s) that shows what the policy assumes of the task
ARTIFACT = "behaviour.json"


def check_benchmark(benchmark: str) -> None:
    """ValueError naming the benchmarks with measures, for any other."""
    if benchmark not in BENCHMARKS:
        raise ValueError(f"benchmark={benchmark!r} has no behaviour measures; they are for "
                         "cheetah_dir, cheetah_vel and ant_dir")


def episode_measures(benchmark: str, obs: np.ndarray) -> dict[str, np.ndarray]:
    """Per-step measures of one episode from its observations (``[steps + 1, dim]``: the
    reset observation first, each step's next observation after it)."""
    check_benchmark(benchmark)
    obs = np.asarray(obs, np.float64)
    if benchmark == "ant_dir":
        after = obs[1:]
        w, x, y, z = after[:, 1], after[:, 2], after[:, 3], after[:, 4]
        return {"x_velocity": after[:, 13], "torso_height": after[:, 0],
                "heading": np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))}
    return {"x_velocity": np.diff(obs[:, -3]) / DT}  # the cheetahs


def evaluation_measures(benchmark: str, trajectories: list[dict], horizon: int) -> dict:
    """One evaluation's measures: ``tasks`` (as evaluated) and, per measure, an array
    ``[task, episode, step]`` (episodes: the K trials, then the test episode; NaN after an
    episode that ended early), encoded by :func:`encode`."""
    check_benchmark(benchmark)
    names = ANT_MEASURES if benchmark == "ant_dir" else CHEETAH_MEASURES
    episodes = [[*t["trials"], t["test"]] for t in trajectories]
    out = {name: np.full((len(episodes), len(episodes[0]), horizon), np.nan, np.float32)
           for name in names}
    for i, eps in enumerate(episodes):
        for e, ep in enumerate(eps):
            for name, v in episode_measures(benchmark, ep["obs"]).items():
                out[name][i, e, :len(v)] = v
    return {"tasks": [t["task"] for t in trajectories],
            **{name: encode(v) for name, v in out.items()}}


def encode(array: np.ndarray) -> dict:
    """A float array as ``{"shape", "dtype": "float16", "base64"}`` (3 significant digits)."""
    a = np.asarray(array, np.float16)
    return {"shape": list(a.shape), "dtype": "float16",
            "base64": base64.b64encode(a.tobytes()).decode("ascii")}


def decode(blob: dict) -> np.ndarray:
    """The array :func:`encode` wrote, as float32."""
    if blob.get("dtype") != "float16":
        raise ValueError(f"an encoded array has dtype float16, got {blob.get('dtype')!r}")
    raw = np.frombuffer(base64.b64decode(blob["base64"]), np.float16)
    return raw.reshape(blob["shape"]).astype(np.float32)


def due(env_steps: int, kept: dict, final: bool) -> bool:
    """Whether the evaluation at ``env_steps`` is kept, given those ``kept`` so far (keyed by
    their env steps): the final one, and the first at or past each milestone."""
    steps = [int(k) for k in kept]
    return final or any(m <= env_steps and not any(k >= m for k in steps) for m in MILESTONES)


def _direction(task: dict) -> float:
    """The sign of x-velocity a direction task pays for (cheetah: ``direction``; Ant: the
    angle's cosine, θ ∈ {0, π})."""
    if "direction" in task:
        return float(np.sign(task["direction"]))
    return float(np.sign(np.cos(task["angle"])))


def measures(benchmark: str, evaluation: dict) -> dict[str, float]:
    """How much the K trials depend on the task and how well the test episode does what it
    asks, from one evaluation's :func:`evaluation_measures`:

    - direction tasks: ``trial_sign`` (the fraction of trials whose mean x-velocity has the
      task's sign), ``test_sign`` (the same for the test episodes), and ``trial1_early`` and
      ``test_early``: the x-velocity in the task's direction (m/s) over the first
      :data:`EARLY_STEPS` steps of trial 1 and of the test episode, averaged over the tasks. The
      first trial starts knowing nothing of the task; a test that starts faster the task's
      way than trial 1 did carries the direction over from the trials;
    - ant_dir, besides: ``trial_full`` and ``test_full``, the fraction of trials (test
      episodes) that ran the whole horizon, the body never leaving the healthy height range;
    - cheetah_vel: ``trial_corr`` (the correlation over tasks of the trials' mean velocity with
      v*) and ``test_error`` (the test episodes' mean |v − v*|, per step).
    """
    v = decode(evaluation["x_velocity"])  # [task, episode, step]
    mean = np.nanmean(v, axis=2)  # per task and episode
    trials, test = mean[:, :-1], mean[:, -1]
    tasks = evaluation["tasks"]
    if benchmark == "cheetah_vel":
        target = np.array([t["velocity"] for t in tasks], float)
        trial_means = trials.mean(1)
        corr = (float(np.corrcoef(trial_means, target)[0, 1])
                if np.std(trial_means) > 0 and np.std(target) > 0 else float("nan"))
        err = np.nanmean(np.abs(v[:, -1] - target[:, None]))
        return {"trial_corr": corr, "test_error": float(err)}
    sign = np.array([_direction(t) for t in tasks])
    early = np.nanmean(v[:, :, :EARLY_STEPS], axis=2) * sign[:, None]  # the task's way, m/s
    out = {"trial_sign": float(np.mean(np.sign(trials) == sign[:, None])),
           "test_sign": float(np.mean(np.sign(test) == sign)),
           "trial1_early": float(np.mean(early[:, 0])), "test_early": float(np.mean(early[:, -1]))}
    if benchmark == "ant_dir":  # an episode that ended early is NaN after its end
        full = ~np.isnan(v[:, :, -1])
        out.update(trial_full=float(np.mean(full[:, :-1])), test_full=float(np.mean(full[:, -1])))
    return out


def measures_table(records, benchmark: str, steps: str | None = None):
    """:func:`measures` per method, the seed the unit: one value per seed (its evaluation at
    ``steps`` env steps, default its last kept one), then per method the mean over the seeds,
    the 95 % t interval of that mean (cut to the range of :data:`BOUNDS`) and n, a seed's
    second record of one config counted once (as the return tables do). Methods in the
    order of :data:`kshot_paper.records.TABLE_ORDER`; records without ``behaviour.json`` are
    left out. Columns: ``method``, ``n``, and per measure ``<measure>`` (the mean),
    ``<measure>_low``, ``<measure>_high`` and ``<measure>_seeds`` (seed: value)."""
    import pandas as pd

    from kshot_paper.effects import t_interval
    from kshot_paper.records import table_rank, unique_configs

    check_benchmark(benchmark)
    per_method: dict[str, list[tuple[int, dict]]] = {}
    for rec in unique_configs([r for r in records if r.behaviour]):  # a seed counts once
        key = steps if steps is not None else max(rec.behaviour, key=int)
        if key not in rec.behaviour:
            raise ValueError(f"{rec.path} kept no evaluation at {key} env steps; it kept "
                             f"{sorted(rec.behaviour, key=int)}")
        per_method.setdefault(rec.label, []).append(
            (rec.config.get("seed"), measures(benchmark, rec.behaviour[key])))
    rank = {rec.label: (table_rank(rec.config), rec.label) for rec in records}
    rows = []
    for label, seeds in sorted(per_method.items(), key=lambda item: rank[item[0]]):
        row = {"method": label, "n": len(seeds)}
        for name in seeds[0][1]:
            values = np.array([m[name] for _, m in seeds], float)
            row[name] = float(values.mean())
            low, high = t_interval(values)
            if name in BOUNDS:  # a fraction or a correlation: its interval stays in range
                low, high = max(low, BOUNDS[name][0]), min(high, BOUNDS[name][1])
            row[f"{name}_low"], row[f"{name}_high"] = low, high
            row[f"{name}_seeds"] = {s: round(float(m[name]), 3) for s, m in seeds}
        rows.append(row)
    return pd.DataFrame(rows)


def measures_markdown(table) -> str:
    """:func:`measures_table` as a markdown table: each measure as ``mean [low, high]`` (the
    seed-level 95 % t interval; a mean alone for one seed), with n."""
    names = [c for c in table.columns
             if c not in ("method", "n") and not c.endswith(("_low", "_high", "_seeds"))]
    head = ["method", "n (seeds)", *(f"{n} (95 % t interval)" for n in names)]
    lines = ["| " + " | ".join(head) + " |", "|" + " --- |" * len(head)]
    for row in table.to_dict("records"):
        cells = []
        for n in names:
            low, high = row[f"{n}_low"], row[f"{n}_high"]
            cell = (f"{row[n]:.2f}" if np.isnan(low) else
                    f"{row[n]:.2f} [{low:.2f}, {high:.2f}]")
            cells.append(cell.replace("-", "−"))
        lines.append(f"| {row['method']} | {row['n']} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def reevaluate(run_dir, record_dir=None, n_eval_tasks: int | None = None) -> tuple[str, dict]:
    """One new evaluation of a run's checkpoint, as :func:`evaluation_measures` plus
    ``reevaluated``: the code that ran it and the returns it gave (``test/return``, and
    ``test/return_unadapted`` of θ). Keyed by the checkpoint's env steps.

    The trials are drawn anew from the checkpoint's random state, so they are not the ones
    the run's own last evaluation drew; with ``record_dir`` the record's config must be the
    checkpoint's (refused, naming the keys that differ, before anything runs)."""
    from kshot_paper.checkpoint import load_trainer
    from kshot_paper.train import code_version

    config = (json.loads((Path(record_dir) / "config.json").read_text())
              if record_dir is not None else None)
    extra = {} if n_eval_tasks is None else {"n_eval_tasks": int(n_eval_tasks)}
    trainer = load_trainer(run_dir, config, **extra)
    cfg = trainer.cfg
    check_benchmark(cfg["benchmark"])  # before the evaluation runs
    metrics, trajectories = trainer.evaluate()
    out = evaluation_measures(cfg["benchmark"], trajectories, cfg["horizon"])
    out["reevaluated"] = {"code": code_version(),
                          **{k: metrics[k] for k in ("test/return", "test/return_unadapted")}}
    return str(trainer.env_steps), out


def add_to_record(record_dir, steps: str, evaluation: dict) -> Path:
    """Write ``evaluation`` into the record's ``behaviour.json`` under ``steps``; an evaluation
    the run itself kept there is never replaced (ValueError). The record's checksums are
    checked before and written anew after."""
    from kshot_paper.records import reseal, verify_checksums

    verify_checksums(record_dir)  # never build on a corrupt record
    path = Path(record_dir) / ARTIFACT
    kept = json.loads(path.read_text()) if path.exists() else {}
    if steps in kept and "reevaluated" not in kept[steps]:
        raise ValueError(f"{path} already holds the run's own evaluation at {steps} env steps")
    kept[steps] = evaluation
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(kept))
    tmp.replace(path)
    reseal(record_dir, ARTIFACT)
    return path


def print_table(folder: Path, steps: str | None = None) -> None:
    """The measures table (markdown) of the records under ``folder``, one benchmark's."""
    from kshot_paper.records import load_records

    recs = [r for r in load_records(folder) if r.behaviour]
    if not recs:
        raise ValueError(f"no COMPLETED record with {ARTIFACT} under {folder}")
    benchmark = recs[0].config["benchmark"]
    print(measures_markdown(measures_table(recs, benchmark, steps)))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m kshot_paper.behaviour",
        description="Evaluate a run's checkpoint once more and keep what its trials and test "
                    "episodes did, in its record's behaviour.json; or, with --table, print "
                    "the measures per method of a benchmark's records")
    ap.add_argument("run_dir", type=Path, nargs="?",
                    help="the folder that holds the run's checkpoint.pt")
    ap.add_argument("record_dir", type=Path, nargs="?",
                    help="the run's published record (its config must be the checkpoint's)")
    ap.add_argument("--tasks", type=int, default=None,
                    help="evaluation tasks (default: the run's n_eval_tasks)")
    ap.add_argument("--table", type=Path, metavar="FOLDER",
                    help="print the measures table of the records under FOLDER (one "
                         "benchmark's) and evaluate nothing")
    ap.add_argument("--steps", default=None,
                    help="with --table: the evaluation, by its env steps (default each "
                         "record's last)")
    args = ap.parse_args(argv)
    if args.table is not None:
        if args.run_dir is not None:
            ap.error("--table takes no RUN_DIR or RECORD_DIR")
        if not args.table.is_dir():
            ap.error(f"--table {args.table} is not a folder")
        try:
            print_table(args.table, args.steps)
        except ValueError as err:
            ap.error(str(err))
        return 0
    if args.run_dir is None or args.record_dir is None:
        ap.error("give RUN_DIR and RECORD_DIR (or --table FOLDER)")
    if args.tasks is not None and args.tasks < 1:
        ap.error(f"--tasks must be ≥ 1, got {args.tasks}")
    steps, evaluation = reevaluate(args.run_dir, args.record_dir, args.tasks)
    path = add_to_record(args.record_dir, steps, evaluation)
    benchmark = json.loads((args.record_dir / "config.json").read_text())["benchmark"]
    said = ", ".join(f"{k} {v:.2f}" for k, v in measures(benchmark, evaluation).items())
    print(f"{path}: evaluation at {steps} env steps, test return "
          f"{evaluation['reevaluated']['test/return']:.1f}; {said}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
