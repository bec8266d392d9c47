"""Returns at fixed env-step budgets, beside the published references (the long preset's tables).

References, shipped in ``kshot_paper/data/`` (provenance in ``docs/pearl_reference.md``):

- ``pearl_paper_logs.csv``: the training logs behind PEARL's Figure 3 (Rakelly et al., 2019),
  PEARL's 5 seeds (:func:`pearl_logs_at`, :func:`pearl_logs_band`) and the MAML-TRPO, ProMP and
  RL² runs it compares with (:func:`baseline_finals`); the README's table and the paper's
  claim (:func:`claim`) are read against these.
- ``pearl_x35f.csv``: TensorBoard logs of a PEARL reimplementation (repository
  ``x35f/meta_rl``, one seed per benchmark), tag ``performance/eval_return`` against
  ``tot_env_steps``, drawn thin in the figure (:func:`pearl_curve`). Its metric is the mean of
  5 episodes after 2 exploration episodes, not one test episode after K trials, and its ant-dir
  draws two random directions, so the comparison is one in kind.
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

import numpy as np
import pandas as pd

from kshot_paper.records import (
    SHORT_LABELS,
    Record,
    load_records,
    off_preset_step_size,
    takes_a_step,
    unique_configs,
)

PEARL_CSV = Path(__file__).with_name("data") / "pearl_x35f.csv"
PEARL_LABEL = "PEARL (reimplementation x35f/meta_rl, 1 seed)"
BUDGETS = (100_000, 300_000, 500_000)


def pearl_curve(benchmark: str, path: str | Path = PEARL_CSV) -> pd.DataFrame:
    """PEARL's logged evaluations of one benchmark: columns ``env_steps``, ``eval_return``."""
    df = pd.read_csv(path)
    known = sorted(df.benchmark.unique())
    if benchmark not in known:
        raise ValueError(f"benchmark={benchmark!r} has no PEARL curve; choose one of {known}")
    return (df[df.benchmark == benchmark][["env_steps", "eval_return"]]
            .sort_values("env_steps").reset_index(drop=True))


#: the training logs behind PEARL's Figure 3 (Rakelly et al., 2019): PEARL's 5 seeds and the
#: MAML, ProMP and RL² runs it compares with (provenance in the anchors' README)
PEARL_LOGS = Path(__file__).with_name("data") / "pearl_paper_logs.csv"
#: the published baselines of those logs, by their ``method`` column, as figures name them
BASELINES = {"maml": "MAML", "promp": "ProMP", "rl2": "RL²"}  # MAML: its TRPO variant


@lru_cache(maxsize=4)
def _read_logs(path: str) -> pd.DataFrame:
    return pd.read_csv(path)  # read once: a table asks for each benchmark, method and budget


def _paper_logs(benchmark: str, method: str, path: str | Path) -> pd.DataFrame:
    df = _read_logs(str(path))
    known = sorted(df.benchmark.unique())
    if benchmark not in known:
        raise ValueError(f"benchmark={benchmark!r} has no PEARL logs; choose one of {known}")
    return df[(df.method == method) & (df.benchmark == benchmark)]


def pearl_logs_band(benchmark: str, top: float = 100_000, points: int = 40,
                    path: str | Path = PEARL_LOGS):
    """PEARL's own runs on ``benchmark`` (5 seeds), each interpolated on ``points`` env steps
    from its first logged evaluation to ``top``: ``(grid, mean, std, n)``, the std over seeds
    with ddof 1."""
    logs = _paper_logs(benchmark, "pearl", path)
    grid = np.linspace(logs.env_steps.min(), top, points)
    runs = [np.interp(grid, g.sort_values("env_steps").env_steps,
                      g.sort_values("env_steps")["return"]) for _, g in logs.groupby("run")]
    return grid, np.mean(runs, 0), np.std(runs, 0, ddof=1), len(runs)


def baseline_finals(benchmark: str, path: str | Path = PEARL_LOGS) -> pd.DataFrame:
    """MAML, ProMP and RL²'s final returns on ``benchmark``: one row per method with its
    figure name, the mean over its runs of each run's last logged return, n, and the env steps
    its runs had taken by then."""
    rows = []
    for method, name in BASELINES.items():
        logs = _paper_logs(benchmark, method, path)
        last = logs.sort_values("env_steps").groupby("run").tail(1)
        rows.append({"method": method, "name": name, "final": float(last["return"].mean()),
                     "n": len(last), "env_steps": int(last.env_steps.max())})
    return pd.DataFrame(rows)


def at_steps(steps, values, budget: float) -> float:
    """Linear interpolation of a logged curve at ``budget`` env steps; NaN outside its range
    (a curve is never extrapolated)."""
    steps, values = np.asarray(steps, float), np.asarray(values, float)
    if len(steps) == 0 or budget < steps[0] or budget > steps[-1]:
        return float("nan")
    return float(np.interp(budget, steps, values))


def pearl_at(benchmark: str, budget: float) -> float:
    curve = pearl_curve(benchmark)
    return at_steps(curve.env_steps, curve.eval_return, budget)


def budget_table(records: list[Record], budgets=BUDGETS,
                 metric: str = "test/return") -> pd.DataFrame:
    """One row per method: mean ± std over seeds of ``metric`` at each budget (interpolated
    between a run's evaluations), the per-seed values, and PEARL's value at the same steps."""
    rows: dict[str, dict] = {}
    for rec in unique_configs(records):
        row = rows.setdefault(rec.label, {"method": rec.label, "seeds": []})
        row["seeds"].append(rec.config.get("seed"))
        for b in budgets:
            row.setdefault(b, []).append(_at(rec, metric, b))
    out = []
    for row in rows.values():
        line = {"method": row["method"], "seeds": len(row["seeds"])}
        for b in budgets:
            v = np.asarray(row[b], float)
            line[f"{b // 1000} k"] = _mean_std(v)
        line["per seed (last budget)"] = ", ".join(
            f"{x:.0f}" if np.isfinite(x) else "—" for x in row[budgets[-1]])
        out.append(line)
    bench = records[0].config.get("benchmark") if records else None
    if bench is not None:
        pearl = {"method": PEARL_LABEL, "seeds": 1, "per seed (last budget)": ""}
        for b in budgets:
            p = pearl_at(bench, b)
            pearl[f"{b // 1000} k"] = f"{p:.0f}" if np.isfinite(p) else "—"
        out.append(pearl)
    return pd.DataFrame(out)


def _mean_std(v: np.ndarray) -> str:
    v = v[np.isfinite(v)]
    if len(v) == 0:
        return "—"
    if len(v) == 1:
        return f"{v[0]:.0f}"
    return f"{v.mean():.0f} ± {v.std(ddof=1):.0f}"


LONG_BENCHMARKS = ("cheetah_dir", "cheetah_vel", "ant_dir")


def _method_key(config: dict) -> tuple[str, str]:
    return config.get("method", "kshot"), config.get("adaptation", "reparam")


def _row_key(config: dict) -> tuple[int, float]:
    key = _method_key(config)
    order = list(SHORT_LABELS).index(key) if key in SHORT_LABELS else len(SHORT_LABELS)
    beta = off_preset_step_size(config)
    return order, -1.0 if beta is None else beta


def _row_label(config: dict, n: int) -> str:
    key = _method_key(config)
    label = SHORT_LABELS.get(key, f"{key[0]}/{key[1]}")
    if takes_a_step(config):
        beta = off_preset_step_size(config)
        label += (f", β = {config['inner_lr']:g}" if beta is None
                  else f", β = {beta:g} (off preset)")
    return label + (f" ×{n}" if n > 1 else "")


def readme_rows(benchmark: str, records: list[Record], budgets=BUDGETS) -> list[list[str]]:
    """The README's rows of one benchmark: per method (runs of different step sizes apart),
    mean ± std over seeds at each budget and, for a method that adapts, θ's own return (no
    step) at the last budget; then PEARL's row. Empty when there is no record."""
    groups: dict[tuple[int, float], list[Record]] = {}
    for rec in unique_configs(records):
        groups.setdefault(_row_key(rec.config), []).append(rec)
    rows = []
    for key in sorted(groups):
        recs = groups[key]
        n = sum(1 for r in recs if len(r.metric("test/return")))  # seeds that give a value
        cells = [benchmark, _row_label(recs[0].config, n)]
        for b in budgets:
            cells.append(_mean_std(np.array([_at(r, "test/return", b) for r in recs])))
        adapts = takes_a_step(recs[0].config)
        cells.append(_mean_std(np.array([_at(r, "test/return_unadapted", budgets[-1])
                                         for r in recs])) if adapts else "")
        rows.append(cells)
    if rows:
        rows.append([benchmark, "PEARL ×5",
                     *(_mean_std(pearl_logs_at(benchmark, b)) for b in budgets), ""])
        finals = baseline_finals(benchmark)
        rows.append([benchmark, ", ".join(f"{r.name} {whole_number(r.final)}" for r in
                                          finals.itertuples())
                     + " (finals at " + ", ".join(f"{r.env_steps / 1e6:.0f} M"
                                                  for r in finals.itertuples()) + ")",
                     *([""] * len(budgets)), ""])
    return rows


def whole_number(x: float) -> str:
    """``x`` rounded to a whole number, with the typographic minus the tables and figures use."""
    return f"{x:.0f}".replace("-", "−")


def pearl_logs_at(benchmark: str, budget: float, path: str | Path = PEARL_LOGS) -> np.ndarray:
    """Each of PEARL's own runs at ``budget`` env steps (interpolated; NaN before its first
    logged evaluation or after its last)."""
    logs = _paper_logs(benchmark, "pearl", path)
    return np.array([at_steps(g.sort_values("env_steps").env_steps,
                              g.sort_values("env_steps")["return"], budget)
                     for _, g in logs.groupby("run")])


def claim(benchmark: str, records: list[Record], budget: int = BUDGETS[-1]) -> str:
    """Whether the paper's Fig. 4 claim holds on ``benchmark``: the method (eq. 17 at its
    preset's step size, mean over seeds at ``budget``) against MAML-TRPO's and ProMP's final
    returns, by how much, and at what fraction of their env steps."""
    method = [r for r in unique_configs(records) if _method_key(r.config) == ("kshot", "reparam")
              and off_preset_step_size(r.config) is None]
    values = np.array([_at(r, "test/return", budget) for r in method])
    values = values[np.isfinite(values)]
    if not len(values):
        return f"{benchmark}: no K-shot record reaches {budget // 1000} k env steps"
    mean = float(values.mean())
    finals = baseline_finals(benchmark).set_index("method").loc[["maml", "promp"]]
    above = [name for name, f in zip(finals.name, finals.final, strict=True) if mean > f]
    verdict = ("above both" if len(above) == 2 else "below both" if not above
               else f"above {above[0]} only")
    gaps = ", ".join(f"{mean - f:+.0f}".replace("-", "−") for f in finals.final)
    steps = finals.env_steps.min()
    return (f"{benchmark}: K-shot {whole_number(mean)} (n = {len(values)}), MAML "
            f"{whole_number(finals.final.iloc[0])}, ProMP {whole_number(finals.final.iloc[1])}: "
            f"{verdict} ({gaps}) at 1/{steps / budget:.0f} of their env steps")


def _at(rec: Record, metric: str, budget: float) -> float:
    m = rec.metric(metric)
    return at_steps(m.step, m.value, budget) if len(m) else float("nan")


def readme_table(root: str | Path = "records/long", benchmarks=LONG_BENCHMARKS,
                 budgets=BUDGETS) -> str:
    """The README's long-preset table, drawn from the COMPLETED records under
    ``root/<benchmark>``: paste the output of ``python -m kshot_paper.budgets`` there."""
    head = ["benchmark", "method", *(f"{b // 1000} k" for b in budgets),
            f"θ (no step), {budgets[-1] // 1000} k"]
    lines = ["| " + " | ".join(head) + " |", "| " + " | ".join("---" for _ in head) + " |"]
    claims = []
    for bench in benchmarks:
        records = load_records(Path(root) / bench)
        if records:
            claims.append(claim(bench, records, budgets[-1]))
        for i, cells in enumerate(readme_rows(bench, records, budgets)):
            name = cells[0] if i == 0 else ""  # a benchmark is named on its first row only
            numbers = [c.replace("-", "−") for c in cells[2:]]  # typographic minus, as the prose
            line = "| " + " | ".join([name, cells[1], *numbers]) + " |"
            while "|  |" in line:  # an empty cell as the other tables write it
                line = line.replace("|  |", "| |")
            lines.append(line)
    return "\n".join(lines) + "\n\n" + "\n".join(f"- {c}." for c in claims)


def main(argv: list[str] | None = None) -> int:
    """``python -m kshot_paper.budgets [ROOT]``: print the README's long-preset table from the
    records under ROOT (default ``records/long``)."""
    import argparse
    import sys

    p = argparse.ArgumentParser(prog="python -m kshot_paper.budgets", description=main.__doc__)
    p.add_argument("root", nargs="?", default="records/long")
    args = p.parse_args(argv)
    if not Path(args.root).is_dir():
        print(f"no such folder: {args.root} (expected the long records, e.g. records/long)",
              file=sys.stderr)
        return 2
    print(readme_table(args.root))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
