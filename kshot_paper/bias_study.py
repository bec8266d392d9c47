"""The numerical bias analysis of section 4.3, built on :mod:`kshot_paper.bias`.

Sweeps for the bias-analysis notebook: the second-order estimators (14) (score function with
⊥) and (16) (reparameterized) against the analytic term (13) as the number of samples N grows
and as the policy's σ changes, and the meta-gradient of one adaptation step through each.
Every number comes from the library's functions for those equations.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pandas as pd
import torch

from kshot_paper import bias

ESTIMATORS = {"(14) score function": bias.score_function_second_order,
              "(16) reparameterized": bias.reparam_second_order}


@dataclass(frozen=True)
class Setting:
    """1-D Gaussian policy N(μ, σ²) with θ = (μ, log σ), critic Q(a) = −k(a − a*)² + b.

    The sweeps report one entry of the 2×2 second-order term, ``element`` (default the
    (log σ, log σ) entry: with θ = μ alone the reparameterized Hessian of a quadratic Q is the
    same for every sample, which would make (16) exact at N = 1 and hide its variance).
    """

    mu: float = 0.0
    sigma: float = 0.5
    k: float = 1.0
    a_star: float = 1.0
    b: float = 0.0
    alpha_temp: float = 0.5
    element: tuple[int, int] = (1, 1)

    @property
    def q(self) -> bias.QuadraticQ:
        return bias.QuadraticQ(self.k, self.a_star, self.b)

    @property
    def theta(self) -> torch.Tensor:
        return torch.tensor([self.mu, math.log(self.sigma)], dtype=torch.float64)

    log_std = None  # θ carries log σ

    def analytic(self, form: str = "true") -> float:
        i, j = self.element
        return float(bias.analytic_second_order(self.theta, self.q, self.alpha_temp,
                                                self.log_std, form=form)[i, j])


def sample_size_sweep(setting: Setting, sample_sizes, repeats: int, seed: int = 0
                      ) -> pd.DataFrame:
    """For each N: ``repeats`` independent N-sample estimates of each estimator.

    Columns: estimator, N, mean (over repeats), bias (mean − analytic (13)), variance of one
    N-sample estimate, ci95 (half-width of the mean's 95 % interval), analytic.
    """
    g = torch.Generator().manual_seed(seed)
    true = setting.analytic()
    rows = []
    for n in sample_sizes:
        eps = torch.randn(repeats, int(n), generator=g, dtype=torch.float64)
        for name, fn in ESTIMATORS.items():
            est = fn(setting.theta, setting.q, setting.alpha_temp, eps, setting.log_std)
            values = est.mean[..., setting.element[0], setting.element[1]].numpy()
            mean = float(values.mean())
            rows.append({"estimator": name, "N": int(n), "mean": mean, "bias": mean - true,
                         "variance": float(values.var(ddof=1)),
                         "ci95": 1.96 * float(values.std(ddof=1)) / math.sqrt(repeats),
                         "analytic": true})
    return pd.DataFrame(rows)


def sigma_sweep(base: Setting, sigmas, n: int, repeats: int, seed: int = 0) -> pd.DataFrame:
    """Bias of each estimator at N samples for several σ, beside the closed-form bias of (14)."""
    rows = []
    for sigma in sigmas:
        s = Setting(base.mu, float(sigma), base.k, base.a_star, base.b, base.alpha_temp,
                    base.element)
        df = sample_size_sweep(s, [n], repeats, seed)
        closed = float(bias.score_function_bias_closed_form(s.theta, s.q, s.alpha_temp,
                                                            s.log_std)[s.element])
        for _, r in df.iterrows():
            rows.append({"estimator": r.estimator, "sigma": float(sigma), "bias": r.bias,
                         "ci95": r.ci95, "closed_form_bias_14": closed})
    return pd.DataFrame(rows)


def meta_gradient_sweep(setting: Setting, q_outer: bias.QuadraticQ, inner_lr: float,
                        sample_sizes, repeats: int, seed: int = 0) -> pd.DataFrame:
    """One adaptation step θ' = θ + inner_lr·∇(inner estimate), then ∇_θ J_out(θ').

    The true meta-gradient is known in closed form (eq. 4); the columns give the error of the
    meta-gradient obtained by differentiating through the score-function step (12) and through
    the reparameterized step (17), over ``repeats`` draws of N samples.
    """
    g = torch.Generator().manual_seed(seed)
    args = (setting.theta, setting.q, q_outer, setting.alpha_temp, inner_lr)
    true = float(bias.true_meta_gradient(*args, log_std=setting.log_std)[setting.element[0]])
    fns = {"(12) score-function step": bias.score_function_meta_gradient,
           "(17) reparameterized step": bias.reparam_meta_gradient}
    rows = []
    for n in sample_sizes:
        eps = torch.randn(repeats, int(n), generator=g, dtype=torch.float64)
        for name, fn in fns.items():
            values = fn(*args, eps, log_std=setting.log_std)[..., setting.element[0]].numpy()
            rows.append({"step": name, "N": int(n), "mean": float(values.mean()),
                         "error": float(values.mean()) - true,
                         "ci95": 1.96 * float(values.std(ddof=1)) / math.sqrt(repeats),
                         "true": true})
    return pd.DataFrame(rows)


def conclusion(sweep: pd.DataFrame, z: float = 1.96) -> dict:
    """At the largest N: is (16) within its 95 % interval of (13), and (14) outside it?"""
    last = sweep[sweep.N == sweep.N.max()].set_index("estimator")
    rep = last.loc["(16) reparameterized"]
    sco = last.loc["(14) score function"]
    return {"N": int(sweep.N.max()), "analytic_13": float(rep.analytic),
            "mean_16": float(rep["mean"]), "ci95_16": float(rep.ci95),
            "mean_14": float(sco["mean"]), "ci95_14": float(sco.ci95),
            "reparam_16_within_ci": bool(abs(rep.bias) <= rep.ci95 * z / 1.96),
            "score_14_outside_ci": bool(abs(sco.bias) > sco.ci95 * z / 1.96)}


def preset_sizes(preset: str) -> dict:
    """Sample sizes and repeats per preset (smoke: seconds in CI)."""
    if preset == "smoke":
        return {"sample_sizes": [1, 10, 100, 1000], "repeats": 100, "sigma_n": 200}
    if preset == "quick":
        return {"sample_sizes": list(np.unique(np.logspace(0, 4, 9).astype(int))),
                "repeats": 200, "sigma_n": 1000}
    return {"sample_sizes": list(np.unique(np.logspace(0, 4.5, 10).astype(int))),
            "repeats": 1000, "sigma_n": 3000}
