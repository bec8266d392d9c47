"""Does the adaptation step help? Two effects with bootstrap 95 % intervals (scipy.stats).

* :func:`within_run_effect` — paired, inside each run: ``test/return − test/return_unadapted``
  at the same evaluation (the same tasks, context and start states; θ' against θ), over the last
  ``last`` evaluations of every seed of a method.
* :func:`method_vs_context_only` — between runs: the method's final test return minus the
  context-only baseline's (``adaptation=none``), resampling the seeds of each.

An interval that holds 0 says the data cannot tell the step from no step. Runs at another step
size than their preset's now (kept from before a preset changed) are never pooled with the
preset's: they get rows of their own.
"""

from __future__ import annotations

import numpy as np
import pandas as pd
from scipy import stats

from kshot_paper.records import Record, by_step_size

CONFIDENCE = 0.95


def _interval(samples: tuple[np.ndarray, ...], statistic, seed: int) -> tuple[float, float]:
    if any(len(s) < 2 for s in samples):
        return float("nan"), float("nan")
    if all(np.ptp(s) == 0 for s in samples):  # no spread: the interval is the point
        v = float(statistic(*samples))
        return v, v
    res = stats.bootstrap(samples, statistic, confidence_level=CONFIDENCE, n_resamples=9999,
                          method="percentile", vectorized=False,
                          rng=np.random.default_rng(seed))
    return float(res.confidence_interval.low), float(res.confidence_interval.high)


def paired_differences(record: Record, last: int = 5) -> np.ndarray:
    """θ' − θ test returns at the last ``last`` evaluations of one run."""
    adapted = record.metric("test/return")
    unadapted = record.metric("test/return_unadapted")
    both = adapted.merge(unadapted, on="step", suffixes=("_adapted", "_unadapted"))
    both = both.tail(last)
    return (both.value_adapted - both.value_unadapted).to_numpy(float)


def within_run_effect(records: list[Record], last: int = 5, seed: int = 0) -> dict:
    """Mean of θ' − θ over the last evaluations of every seed, with its 95 % interval."""
    diffs = [paired_differences(r, last) for r in records]
    pooled = np.concatenate(diffs) if diffs else np.zeros(0)
    low, high = _interval((pooled,), np.mean, seed)
    return {"effect": "θ' − θ (same run)", "mean": float(pooled.mean()) if len(pooled) else
            float("nan"), "low": low, "high": high, "n": int(len(pooled)),
            "seeds": len(records),
            "per_seed": [round(float(d.mean()), 3) if len(d) else None for d in diffs]}


def method_vs_context_only(method: list[Record], context_only: list[Record],
                           seed: int = 0) -> dict:
    """Final test return of the method minus that of context only, seeds resampled."""
    a = np.array([r.info["final_eval"]["test/return"] for r in method], float)
    b = np.array([r.info["final_eval"]["test/return"] for r in context_only], float)
    mean = float(a.mean() - b.mean()) if len(a) and len(b) else float("nan")
    low, high = _interval((a, b), lambda x, y: np.mean(x) - np.mean(y), seed)
    return {"effect": "method − context only (final)", "mean": mean, "low": low,
            "high": high, "n": f"{len(a)} vs {len(b)}", "seeds": len(a) + len(b),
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
