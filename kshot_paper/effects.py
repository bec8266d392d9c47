"""Does the adaptation step help? Two effects with seed-level 95 % intervals (scipy.stats).

The seed is the unit: a run's evaluations are not independent of each other, so each effect is
reduced to one number per seed first.

* :func:`within_run_effect` — paired, inside each run: ``test/return − test/return_unadapted``
  at the same evaluation (the same tasks, context and start states; θ' against θ), averaged
  over the last ``last`` evaluations of each seed; a t interval over the n seed means.
* :func:`method_vs_context_only` — between runs: the method's final test return minus the
  context-only baseline's (``adaptation=none``); Welch's t interval over the two groups of
  seeds, and the exact permutation test's two-sided p over every split of the seeds.

The intervals are scipy's, not rliable's stratified bootstrap: rliable 1.2.0 (its newest
release) needs ``arch<8``, and arch 7.2 does not import with the lock's pandas 3.1; and with 2–3
seeds per benchmark a bootstrap over seeds resamples from very few values.

An interval that holds 0 says the data cannot tell the step from no step. Runs at another step
size than their preset's now (kept from before a preset changed) are never pooled with the
preset's: they get rows of their own.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pandas as pd
from scipy import stats

from kshot_paper.records import Record, by_step_size

CONFIDENCE = 0.95


def t_interval(values: np.ndarray) -> tuple[float, float]:
    """The 95 % t interval of the mean of ``values`` (one per seed); NaN below 2 values, the
    point itself when they do not spread."""
    v = np.asarray(values, float)
    if len(v) < 2:
        return float("nan"), float("nan")
    half = stats.t.ppf(0.5 + CONFIDENCE / 2, len(v) - 1) * v.std(ddof=1) / math.sqrt(len(v))
    return float(v.mean() - half), float(v.mean() + half)


def welch_interval(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    """Welch's 95 % t interval of mean(a) − mean(b); NaN when a side has one value."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    if len(a) < 2 or len(b) < 2:
        return float("nan"), float("nan")
    va, vb = a.var(ddof=1) / len(a), b.var(ddof=1) / len(b)
    diff = float(a.mean() - b.mean())
    if va + vb == 0:
        return diff, diff
    df = (va + vb) ** 2 / (va ** 2 / (len(a) - 1) + vb ** 2 / (len(b) - 1))
    half = stats.t.ppf(0.5 + CONFIDENCE / 2, df) * math.sqrt(va + vb)
    return diff - half, diff + half


def permutation_p(a: np.ndarray, b: np.ndarray) -> float:
    """The exact two-sided permutation p of mean(a) − mean(b): the fraction of all ways to
    split the pooled seeds into groups of len(a) and len(b) whose |difference| is at least the
    observed one (3 vs 3: 20 splits, so p is a multiple of 0.05 and never below 0.1)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    if len(a) == 0 or len(b) == 0:
        return float("nan")
    pooled = np.concatenate([a, b])
    observed = abs(a.mean() - b.mean())
    hits = total = 0
    for idx in itertools.combinations(range(len(pooled)), len(a)):
        mask = np.zeros(len(pooled), bool)
        mask[list(idx)] = True
        total += 1
        hits += abs(pooled[mask].mean() - pooled[~mask].mean()) >= observed - 1e-9
    return hits / total


def paired_differences(record: Record, last: int = 5) -> np.ndarray:
    """θ' − θ test returns at the last ``last`` evaluations of one run."""
    adapted = record.metric("test/return")
    unadapted = record.metric("test/return_unadapted")
    both = adapted.merge(unadapted, on="step", suffixes=("_adapted", "_unadapted"))
    both = both.tail(last)
    return (both.value_adapted - both.value_unadapted).to_numpy(float)


def within_run_effect(records: list[Record], last: int = 5) -> dict:
    """θ' − θ averaged over each seed's last evaluations, then over the seeds, with the t
    interval over the seed means."""
    diffs = [paired_differences(r, last) for r in records]
    means = np.array([d.mean() for d in diffs if len(d)], float)
    low, high = t_interval(means)
    return {"effect": "θ' − θ (same run)", "mean": float(means.mean()) if len(means) else
            float("nan"), "low": low, "high": high, "n": int(len(means)),
            "seeds": len(records), "interval": f"t over {len(means)} seed means", "p": None,
            "per_seed": [round(float(d.mean()), 3) if len(d) else None for d in diffs]}


def method_vs_context_only(method: list[Record], context_only: list[Record]) -> dict:
    """Final test return of the method minus that of context only: Welch's interval over the
    seeds and the exact permutation test's p."""
    a = np.array([r.info["final_eval"]["test/return"] for r in method], float)
    b = np.array([r.info["final_eval"]["test/return"] for r in context_only], float)
    mean = float(a.mean() - b.mean()) if len(a) and len(b) else float("nan")
    low, high = welch_interval(a, b)
    return {"effect": "method − context only (final)", "mean": mean, "low": low,
            "high": high, "n": f"{len(a)} vs {len(b)}", "seeds": len(a) + len(b),
            "interval": f"Welch t over {len(a)} + {len(b)} seeds", "p": permutation_p(a, b),
            "per_seed": [round(float(v), 3) for v in a] + [round(float(v), 3) for v in b]}


def _is(rec: Record, method: str, adaptation: str) -> bool:
    return (rec.config.get("method") == method and rec.config.get("adaptation") == adaptation
            and rec.config.get("outer_estimator", "critic") == "critic")


def adaptation_effects(records: list[Record], last: int = 5) -> pd.DataFrame:
    """Both effects for one benchmark's records (the method is eq. 17's K-shot at its preset's
    step size). Method runs at another step size get a within-run row of their own, whose
    ``benchmark`` names it (``"cheetah_dir, β = 0.1"``); they are not compared with context
    only, which has no step size."""
    by_beta = by_step_size([r for r in records if _is(r, "kshot", "reparam")])
    method = by_beta.pop(None, [])
    context = [r for r in records if _is(r, "kshot", "none")]
    bench = records[0].config.get("benchmark") if records else None
    rows = []
    if method:
        rows.append({"benchmark": bench, **within_run_effect(method, last)})
    if method and context:
        rows.append({"benchmark": bench, **method_vs_context_only(method, context)})
    for beta in sorted(by_beta):
        rows.append({"benchmark": f"{bench}, β = {beta:g}",
                     **within_run_effect(by_beta[beta], last)})
    return pd.DataFrame(rows)
