"""The meta-gradient of each adaptation estimator on one replay batch: size, noise, direction.

Why a score-function reference (eq. 12) can fail to train θ where the reparameterized one
(eq. 17) trains it: both are differentiated through their step θ'_i = θ + β ∇_θ J_i(θ), so the
meta-gradient is (I + β ∇²_θ J_i)ᵀ ∇_θ' J_meta(θ'_i), and the two estimators' Hessian terms
differ (eq. 14 against eq. 16; :mod:`kshot_paper.bias` for the closed forms). Here that is
measured on a trained run's checkpoint: for the batch's replay meta-objective (the one
:meth:`kshot_paper.trainer.KShotTrainer.replay_meta_update` ascends), the gradient in θ over
many draws of the step's noise and of the outer ε, for each estimator and step size β
(``inner_lr``), with and without its second-order term (``first_order``).

``β = 0`` is the context-only gradient (θ' = θ): every estimator gives it exactly on the same
draws, which is the reference each row's direction is compared with.

:func:`step_curvature` says where an estimator's step turns the meta-gradient around: the
step's Jacobian I + β H (H the Hessian of the inner objective in θ) has the eigenvalue 1 + β λ
along each eigenvector of H, so once β > 1/|λ| for a negative λ the meta-gradient is pushed
backwards along it.

Command line (prints a markdown table)::

    python -m kshot_paper.gradient_check runs/quick/cheetah_dir/3 --draws 32 --batches 4
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path

import pandas as pd
import torch

from kshot_paper.checkpoint import load_checkpoint
from kshot_paper.rules import ADAPTATIONS
from kshot_paper.trainer import KShotTrainer

#: the adaptations that take a step (each has an estimator of its gradient)
ESTIMATORS = tuple(name for name, a in ADAPTATIONS.items() if a.step_size_key is not None)
INNER_LRS = (0.1, 0.03, 0.01, 0.003)


@dataclass(frozen=True)
class Setting:
    estimator: str
    inner_lr: float
    first_order: bool = False

    @property
    def label(self) -> str:
        return f"{self.estimator} β={self.inner_lr:g}{' first-order' if self.first_order else ''}"


def trainer_from_checkpoint(run_dir: str | Path) -> KShotTrainer:
    """The trainer of a run's checkpoint (networks, optimizers, replay buffer, random streams),
    on the CPU."""
    state = load_checkpoint(run_dir)
    trainer = KShotTrainer({**state["config"], "device": "cpu", "progress": False})
    trainer.load_state_dict(state["trainer"])
    return trainer


def meta_gradient_draws(trainer: KShotTrainer, batch: dict, ctx_all: torch.Tensor,
                        setting: Setting, draws: int, seed: int = 0) -> torch.Tensor:
    """``[draws, P]``: the gradient in θ of the replay meta-objective, one row per draw of the
    step's noise and the outer ε (draw d seeds the trainer's torch stream with ``seed + d``,
    so two settings see the same draws)."""
    if draws < 2:
        raise ValueError(f"draws={draws}: at least 2 are needed to measure a spread")
    params = [p for p in trainer.policy.parameters() if p.requires_grad]
    rows = []
    for d in range(draws):
        trainer.rngs.torch.manual_seed(seed + d)
        objective, _ = trainer.replay_meta_objective(
            batch, ctx_all.detach(), adaptation=setting.estimator, inner_lr=setting.inner_lr,
            first_order=setting.first_order)
        grads = torch.autograd.grad(objective, params)
        rows.append(torch.cat([g.reshape(-1) for g in grads]).detach())
    return torch.stack(rows)


def extreme_eigenvalue(fn, params: list[torch.Tensor], iterations: int = 30,
                       seed: int = 0) -> float:
    """The eigenvalue of largest magnitude of the Hessian of the scalar ``fn()`` in ``params``,
    by power iteration on Hessian-vector products (double backward)."""
    if iterations < 1:
        raise ValueError(f"iterations={iterations}: at least 1 is needed")
    grads = torch.autograd.grad(fn(), params, create_graph=True)
    gen = torch.Generator().manual_seed(seed)
    v = [torch.randn(p.shape, generator=gen, dtype=p.dtype) for p in params]
    lam = 0.0
    for _ in range(iterations):
        norm = torch.sqrt(sum((x * x).sum() for x in v))
        v = [x / norm for x in v]
        hv = torch.autograd.grad(grads, params, v, retain_graph=True)
        lam = float(sum((a * b).sum() for a, b in zip(hv, v, strict=True)))
        v = [x.detach() for x in hv]
    return lam


def step_curvature(trainer: KShotTrainer, batch: dict, ctx_all: torch.Tensor, estimator: str,
                   sequence: int = 0, iterations: int = 30, seed: int = 0) -> float:
    """λ: the Hessian eigenvalue of largest magnitude of ``estimator``'s inner objective
    (eq. (15) for "reparam", eq. (12)'s surrogate for "score") on the trial part of one
    sequence of ``batch``, in θ; the step's Jacobian flips that direction once β > 1/|λ|
    (for λ < 0)."""
    from kshot_paper import adaptation as adapt_eqs

    if estimator not in ESTIMATORS:
        raise ValueError(f"estimator must be one of {ESTIMATORS}, got {estimator!r}")
    cut = trainer._trial_length(batch)
    valid = batch["mask"][sequence] & ~batch["is_test"][sequence]
    if cut is not None:
        valid = valid & (torch.arange(valid.shape[0]) < cut)
    obs, ctx = batch["obs"][sequence][valid], ctx_all[sequence, :-1][valid].detach()
    gen = torch.Generator().manual_seed(seed)
    eps = torch.randn(obs.shape[0], trainer.act_dim, generator=gen)
    theta = {n: p.detach().clone().requires_grad_(True)
             for n, p in trainer.policy.named_parameters()}
    alpha = float(trainer.alpha)
    est = adapt_eqs.ESTIMATORS[estimator]
    noise = eps
    if est.noise == "pre_tanh":  # the stored action's pre-tanh value, from that ε
        with torch.no_grad():
            noise = trainer.policy(obs, ctx, eps)[2]

    def fn():
        return est.reference(theta, trainer.policy, trainer.q_net, obs, ctx, noise, alpha)
    return extreme_eigenvalue(fn, list(theta.values()), iterations, seed)


def spread(draws: torch.Tensor, reference: torch.Tensor | None = None) -> dict[str, float]:
    """Size and noise of a gradient estimated by ``draws`` (``[R, P]``).

    ``mean_norm``: ‖ḡ‖; ``draw_norm``: the root mean square of ‖g_r‖; ``noise_to_signal``:
    the mean of ‖g_r − ḡ‖² over ‖ḡ‖² (above 1, one draw's direction is mostly noise);
    ``cosine_to_reference``: the cosine of ḡ with ``reference`` (a mean gradient).
    """
    mean = draws.mean(0)
    out = {"mean_norm": float(mean.norm()),
           "draw_norm": float(draws.norm(dim=1).pow(2).mean().sqrt()),
           "noise_to_signal": float((draws - mean).pow(2).sum(1).mean() / mean.pow(2).sum())}
    if reference is not None:
        out["cosine_to_reference"] = float(torch.nn.functional.cosine_similarity(
            mean, reference, dim=0))
    return out


def compare(trainer: KShotTrainer, settings: list[Setting] | None = None, draws: int = 32,
            batches: int = 4, seed: int = 0, progress: bool = True) -> pd.DataFrame:
    """One row per setting and replay batch: :func:`spread` of its draws, the cosine to the
    context-only gradient (β = 0) on the same batch and draws, and ``ratio_to_context_only``
    (‖ḡ‖ over the context-only ‖ḡ‖)."""
    if settings is None:
        settings = [Setting(e, lr, fo) for e in ESTIMATORS for lr in INNER_LRS
                    for fo in (False, True)]
    if batches < 1:
        raise ValueError(f"batches={batches}: at least 1 replay batch is needed")
    if len(trainer.replay) == 0:
        raise ValueError("the trainer's replay buffer is empty: load a checkpoint of a run "
                         "that has trained")
    rows = []
    for b in range(batches):
        batch, ctx_all = trainer.replay_batch()
        base = meta_gradient_draws(trainer, batch, ctx_all, Setting("reparam", 0.0), draws, seed)
        base_mean = base.mean(0)
        rows.append({"batch": b, "setting": "context only (β=0)", "estimator": "none",
                     "inner_lr": 0.0, "first_order": False, **spread(base, base_mean),
                     "ratio_to_context_only": 1.0})
        for s in settings:
            g = meta_gradient_draws(trainer, batch, ctx_all, s, draws, seed)
            stats = spread(g, base_mean)
            rows.append({"batch": b, "setting": s.label, "estimator": s.estimator,
                         "inner_lr": s.inner_lr, "first_order": s.first_order, **stats,
                         "ratio_to_context_only": stats["mean_norm"] / float(base_mean.norm())})
            if progress:
                print(f"batch {b + 1}/{batches}: {s.label}: |g| {stats['mean_norm']:.3g}, "
                      f"noise/signal {stats['noise_to_signal']:.3g}", file=sys.stderr)
    return pd.DataFrame(rows)


def summary(table: pd.DataFrame) -> pd.DataFrame:
    """The per-batch rows of :func:`compare` averaged over batches, in their order."""
    cols = ["mean_norm", "draw_norm", "noise_to_signal", "cosine_to_reference",
            "ratio_to_context_only"]
    return table.groupby("setting", sort=False)[cols].mean().reset_index()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m kshot_paper.gradient_check",
                                 description="Meta-gradients of eq. (17) and eq. (12) on a "
                                 "trained run's replay batches")
    ap.add_argument("run", help="a run folder holding checkpoint.pt")
    ap.add_argument("--draws", type=int, default=32)
    ap.add_argument("--batches", type=int, default=4)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--inner-lr", type=float, action="append", dest="inner_lrs",
                    help=f"a step size β to compare (repeatable; default {INNER_LRS})")
    args = ap.parse_args(argv)
    lrs = tuple(args.inner_lrs or INNER_LRS)
    if any(lr <= 0 for lr in lrs):
        ap.error(f"--inner-lr must be positive (β = 0 is the reference row), got {lrs}")
    from kshot_paper.records import markdown

    trainer = trainer_from_checkpoint(args.run)
    print(f"{args.run}: {trainer.cfg['benchmark']}, adaptation={trainer.cfg['adaptation']}, "
          f"iteration {trainer.iteration}, {trainer.env_steps} env steps")
    batch, ctx_all = trainer.replay_batch()
    for est in ESTIMATORS:
        lams = [step_curvature(trainer, batch, ctx_all, est, sequence=i)
                for i in range(batch["obs"].shape[0])]
        print(f"{est}: Hessian eigenvalue of largest magnitude of the inner objective, per "
              f"sequence: {', '.join(f'{lam:.4g}' for lam in lams)} (the step's Jacobian "
              f"flips a direction once β > {1 / max(abs(lam) for lam in lams):.3g})")
    settings = [Setting(e, lr, fo) for e in ESTIMATORS for lr in lrs for fo in (False, True)]
    print(markdown(summary(compare(trainer, settings, draws=args.draws, batches=args.batches,
                                   seed=args.seed)), floats="{:.3g}"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
