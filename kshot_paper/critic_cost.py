"""Where a critic step's time goes: the matrix-product kernels per shape, and the step's fixed
cost. Two rows of ``python -m kshot_paper.bench`` (its docstring lists every row):

- ``critic_kernels/<benchmark>``: one critic step (a batch drawn from D, its contexts recomputed,
  L^Q + L^V) under torch's profiler, its operators' time split into the MLPs' matrix products
  (``aten::addmm``, ``aten::mm``, ``aten::bmm``), the LSTM's fused kernels and the rest; each
  product shape's GFLOP/s as a fraction of the bare product of :func:`~kshot_paper.bench.
  matmul_peak_row`'s shape, timed on the same (profiler's) clock; and ``ceiling``: the fraction
  of that peak the whole step would reach if everything but the products and the LSTM cost
  nothing. A ceiling under a target means no cut in the rest can meet it: the kernels at the
  step's shapes hold it back.
- ``critic_fixed_cost/<benchmark>``: the step's CPU time against its valid transitions, the
  preset's sequences cut to several horizons, fitted by least squares as ``fixed + slope · n``.
  The fixed part (optimizer steps, clipping, the soft update, the dispatch of a few hundred
  operators) is paid per step whatever the batch holds, so a benchmark whose batches hold few
  transitions (Ant's early terminations) pays more per transition.
"""

from __future__ import annotations

import numpy as np
import torch

PRODUCT_OPS = ("aten::mm", "aten::addmm", "aten::bmm", "aten::baddbmm")
LSTM_OPS = ("aten::mkldnn_rnn_layer", "aten::mkldnn_rnn_layer_backward")


def _critic_step(trainer):
    batch, ctx_all = trainer.replay_batch()
    trainer.critic_update(batch, ctx_all)
    return batch


def _profiled(fn, calls: int):
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU], record_shapes=True, with_flops=True) as prof:
        for _ in range(calls):
            fn()
    return prof.key_averages(group_by_input_shape=True)


def bare_peak_gflops(rows: int = 1200, width: int = 256, calls: int = 100) -> float:
    """GFLOP/s of the bare ``addmm`` of the critic's hidden-layer shape, on the profiler's
    clock (so that the step's kernels and the peak are timed alike)."""
    g = torch.Generator().manual_seed(0)
    x, w, b = (torch.randn(rows, width, generator=g), torch.randn(width, width, generator=g),
               torch.randn(width, generator=g))
    torch.addmm(b, x, w)
    events = _profiled(lambda: torch.addmm(b, x, w), calls)
    us = sum(e.self_cpu_time_total for e in events if e.key == "aten::addmm")
    return 2 * rows * width * width * calls / (us * 1e-6) / 1e9


def lstm_flops(trainer, batch) -> float:
    """The LSTM's gate products in one critic step (forward and the backward's two), which run
    in one fused kernel that the profiler counts no FLOPs for; 0 for the oracle."""
    if trainer.oracle:
        return 0.0
    lstm = trainer.encoder.lstm
    rows = batch["obs"].shape[0] * batch["obs"].shape[1]
    return 3.0 * rows * 2 * 4 * lstm.hidden_size * (lstm.input_size + lstm.hidden_size)


def kernels_row(trainer, benchmark: str, steps: int = 10, top: int = 8) -> dict:
    """``critic_kernels/<benchmark>`` (the module docstring) for ``trainer`` with D filled."""
    _critic_step(trainer)
    drawn = []
    events = _profiled(lambda: drawn.append(_critic_step(trainer)), steps)
    peak = bare_peak_gflops()
    total = sum(e.self_cpu_time_total for e in events)
    products = [e for e in events if e.key in PRODUCT_OPS]
    t_products = sum(e.self_cpu_time_total for e in products)
    t_lstm = sum(e.self_cpu_time_total for e in events if e.key in LSTM_OPS)
    mlp_flops = sum(e.flops for e in products)
    flops = mlp_flops + sum(lstm_flops(trainer, b) for b in drawn)
    shapes = []
    for e in sorted(products, key=lambda e: -e.self_cpu_time_total)[:top]:
        rate = e.flops / (e.self_cpu_time_total * 1e-6) / 1e9
        shapes.append({"op": e.key, "shapes": [list(s) for s in e.input_shapes if s],
                       "calls_per_step": e.count / steps,
                       "share_of_step": e.self_cpu_time_total / total,
                       "gflop_per_s": rate, "fraction_of_peak": rate / peak})
    products_rate = mlp_flops / (t_products * 1e-6) / 1e9
    lstm_rate = (flops - mlp_flops) / (t_lstm * 1e-6) / 1e9 if t_lstm else 0.0
    return {"row": f"critic_kernels/{benchmark}", "steps": steps,
            "peak_gflop_per_s": peak,
            "share": {"products": t_products / total, "lstm": t_lstm / total,
                      "rest": 1 - (t_products + t_lstm) / total},
            "products_fraction_of_peak": products_rate / peak,
            "lstm_fraction_of_peak": lstm_rate / peak,
            "step_fraction_of_peak": flops / (total * 1e-6) / 1e9 / peak,
            "ceiling": flops / ((t_products + t_lstm) * 1e-6) / 1e9 / peak,
            "slowest_shapes": shapes}


def _check_cuts(cuts, what: str) -> None:
    """ValueError unless ``cuts`` starts at 1 (the preset's own ``what``, at which the fits are
    read) and holds integers >= 1."""
    if not cuts or cuts[0] != 1 or any(c < 1 for c in cuts):
        raise ValueError(f"cuts={cuts!r}: the first must be 1 (the preset's own {what}), the "
                         "rest integers >= 1")


def fixed_cost_row(benchmark: str, steps: int = 12, preset: str = "quick",
                   cuts=(1, 2, 4), **sizes) -> dict:
    """``critic_fixed_cost/<benchmark>`` (the module docstring): the preset's trainer at its
    horizon H and at H // c for each further ``cut`` c (the sequences K+1 episodes of it), one
    warm-up iteration to fill D, then ``steps`` critic steps timed one by one (CPU seconds of
    this process). ``sizes`` override the preset's (the tests shrink it)."""
    from kshot_paper.bench import Stopwatch, trainer_config
    from kshot_paper.trainer import KShotTrainer

    _check_cuts(cuts, "horizon")
    base = trainer_config(benchmark, preset, **sizes)["horizon"]
    horizons = [max(1, base // c) for c in cuts]
    points = []
    for horizon in horizons:
        trainer = KShotTrainer(trainer_config(benchmark, preset, **{**sizes,
                                                                    "horizon": horizon}))
        trainer.iterate()
        _critic_step(trainer)
        for _ in range(steps):
            with Stopwatch() as watch:
                batch = _critic_step(trainer)
            points.append((int(batch["host"]["mask"].sum()), watch.cpu))
    fit = fit_fixed_cost(points, f"{benchmark} at horizons {list(horizons)}")
    return {"row": f"critic_fixed_cost/{benchmark}", "horizons": list(horizons),
            "points": [[int(a), float(b)] for a, b in points], **fit,
            "median_transitions_at_preset": float(np.median([a for a, _ in points[:steps]]))}


def transition_fixed_cost_row(benchmark: str, preset: str = "strong", steps: int = 24,
                              cuts=(1, 2, 4), **sizes) -> dict:
    """``critic_fixed_cost/<benchmark>/<preset>`` for a preset whose critic steps draw
    ``batch_transitions`` independent transitions (the strong one): its update loop's critic
    steps (a fresh encoding every ``encoder_every``) timed one by one at that batch and at
    batch // c for each further ``cut`` c, after a short warm-up iteration fills D."""
    from kshot_paper.bench import Stopwatch, trainer_config
    from kshot_paper.trainer import KShotTrainer

    cfg = trainer_config(benchmark, preset, **sizes)
    base = cfg["batch_transitions"]
    if not base:
        raise ValueError(f"{benchmark} {preset}: batch_transitions is 0 (whole sequences); "
                         "fixed_cost_row fits those over horizons")
    _check_cuts(cuts, "batch")
    trainer = KShotTrainer({**cfg, "critic_updates": 2, "replay_meta_updates": 1})
    trainer.iterate()
    every, points = cfg["encoder_every"], []
    for n in [max(1, base // c) for c in cuts]:
        trainer.cfg["batch_transitions"] = n
        trainer.transition_updates(False)
        for u in range(steps):
            with Stopwatch() as watch:
                trainer.transition_updates(False, reuse=u % every > 0)
            points.append((n, watch.cpu))
    trainer.cfg["batch_transitions"] = base
    fit = fit_fixed_cost(points, f"{benchmark} {preset}")
    at = fit["fixed_ms"] + fit["per_transition_us"] * base / 1e3
    return {"row": f"critic_fixed_cost/{benchmark}/{preset}", "batches": sorted({n for n, _ in
                                                                                 points}),
            "points": [[int(a), float(b)] for a, b in points], **fit,
            "median_transitions_at_preset": float(base),
            "fixed_share_at_preset": fit["fixed_ms"] / at}


def fit_fixed_cost(points, what: str = "the timed steps") -> dict:
    """Least squares of seconds on transitions, ``t = fixed + slope · n``, over ``points``
    ``[(n, t), ...]``: ``fixed_ms``, ``per_transition_us`` and the fit's root-mean-square
    residual."""
    n, t = np.array(points, dtype=float).T
    if np.ptp(n) == 0:
        raise ValueError(f"{what}: every timed batch held {int(n[0])} transitions; a fit of "
                         "the fixed cost needs batches of different sizes")
    slope, fixed = np.polyfit(n, t, 1)
    residual = t - (fixed + slope * n)
    return {"fixed_ms": 1e3 * float(fixed), "per_transition_us": 1e6 * float(slope),
            "residual_ms": 1e3 * float(np.sqrt(np.mean(residual ** 2)))}


def fixed_cost_verdict(rows: dict[str, dict], first: str, other: str,
                       bound: float = 1.25) -> dict:
    """What the two fits say about ``other``'s per-transition cost over ``first``'s, each at its
    preset's median batch: the ratio the fits give; the ratio if ``other``'s slope were
    ``first``'s (the part its fixed cost makes); and the fixed cost at which ``other``'s ratio
    would be ``bound`` with its own slope (negative: no fixed cost could meet it)."""
    a, b = rows[first], rows[other]
    na, nb = a["median_transitions_at_preset"], b["median_transitions_at_preset"]
    per_a = a["fixed_ms"] * 1e3 / na + a["per_transition_us"]

    def per_b(fixed_ms, slope_us):
        return fixed_ms * 1e3 / nb + slope_us

    return {"row": f"critic_fixed_cost/{other}_vs_{first}",
            "ratio": per_b(b["fixed_ms"], b["per_transition_us"]) / per_a,
            "ratio_with_first_slope": per_b(b["fixed_ms"], a["per_transition_us"]) / per_a,
            "slope_ratio": b["per_transition_us"] / a["per_transition_us"],
            "fixed_ms": b["fixed_ms"],
            "fixed_ms_for_bound": (bound * per_a - b["per_transition_us"]) * nb / 1e3,
            "bound": bound}
