"""The adaptation step's gain as a function of its step size β, on one trained θ.

A run trains θ for the step size it was configured with. This module asks a cheaper question of
its checkpoint: with θ, the critic and the encoder fixed, what return does θ' = U(θ, D̂) reach at
other step sizes? Each round samples the K trial episodes of every evaluation task once, then
adapts on those same trials at every β and runs the test episode of each θ' from the same reset
seeds, so the returns differ only through β (β = 0 is θ itself). A round's spread across β is
therefore a paired comparison; rounds draw new trials.

The answer is about a fixed θ: a θ trained at another β would differ too (the meta-gradient of
eq. (17) depends on β), so this guides which step sizes are worth training, it does not replace
training them. Command line::

    python -m kshot_paper.step_sizes runs/long/cheetah_dir/3 --betas 0 0.01 0.03 0.1 --rounds 4
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

DEFAULT_BETAS = (0.0, 0.003, 0.01, 0.03, 0.1)


def check_betas(betas) -> tuple[float, ...]:
    """Finite, non-negative step sizes, each once, in increasing order."""
    values = tuple(float(b) for b in betas)
    if not values:
        raise ValueError("step_sizes needs at least one step size β")
    bad = [b for b in values if not np.isfinite(b) or b < 0]
    if bad:
        raise ValueError(f"step sizes must be finite and ≥ 0, got {bad}")
    return tuple(sorted(set(values)))


def load_trainer(run_dir: str | Path, n_eval_tasks: int | None = None):
    """The trainer of a run's checkpoint (``run_dir`` holds ``checkpoint.pt``), ready to evaluate.

    ``n_eval_tasks`` replaces the run's number of evaluation tasks (it changes no network)."""
    from kshot_paper.checkpoint import load_trainer as load

    # a bad n_eval_tasks is refused, naming it, by the trainer's config rules
    trainer = load(run_dir, **({} if n_eval_tasks is None else {"n_eval_tasks": n_eval_tasks}))
    if trainer.cfg["adaptation"] == "none":
        raise ValueError(f"{run_dir}: its run trained with adaptation 'none', which has no step "
                         "size; sweep a run of eq. (17) or eq. (12)")
    return trainer


def sweep(trainer, betas=DEFAULT_BETAS, rounds: int = 2) -> dict:
    """Test returns of θ' at each step size, paired within each round.

    Returns ``{"betas": [...], "returns": [[per task] per β] per round, "trained_beta": β₀}``:
    ``returns[r][j][i]`` is task i's test return in round r at ``betas[j]``."""
    betas = check_betas(betas)
    if int(rounds) < 1:
        raise ValueError(f"rounds must be ≥ 1, got {rounds}")
    cfg = trainer.cfg
    trained = cfg["inner_lr"]
    n = cfg["n_eval_tasks"]
    tasks = trainer.evaluation_tasks()
    out = []
    try:
        for _ in range(int(rounds)):
            trial, carry = trainer.sample_trials(trainer.eval_envs, tasks)
            seeds = trainer._seeds(1, n)
            per_beta = []
            for beta in betas:
                cfg["inner_lr"] = beta
                params = (trainer.stacked_theta(n) if beta == 0
                          else trainer.adapt(trial, create_graph=False))
                test = trainer.run_adapted(trainer.eval_envs, params, carry,
                                           cfg["eval_deterministic"], seeds)
                per_beta.append(test.episode_returns().reshape(n).tolist())
            out.append(per_beta)
    finally:
        cfg["inner_lr"] = trained
    return {"betas": list(betas), "returns": out, "trained_beta": trained,
            "env_steps": trainer.env_steps, "n_eval_tasks": n, "benchmark": cfg["benchmark"],
            "method": cfg["method"], "adaptation": cfg["adaptation"], "seed": cfg["seed"]}


def summary(result: dict) -> list[dict]:
    """Per β: the mean test return over rounds and tasks, and its paired difference to β = 0
    (mean and standard error over rounds × tasks), where β = 0 was swept."""
    r = np.asarray(result["returns"], dtype=float)  # rounds × betas × tasks
    betas = result["betas"]
    base = r[:, betas.index(0.0)] if 0.0 in betas else None
    rows = []
    for j, beta in enumerate(betas):
        row = {"beta": beta, "return": float(r[:, j].mean())}
        if base is not None:
            d = (r[:, j] - base).ravel()
            row["gain"] = float(d.mean())
            row["gain_se"] = float(d.std(ddof=1) / np.sqrt(d.size)) if d.size > 1 else float("nan")
        rows.append(row)
    return rows


def markdown(result: dict) -> str:
    rows = summary(result)
    lines = [f"θ' at {result['env_steps']:,} env steps (trained at β = {result['trained_beta']:g}; "
             f"{len(result['returns'])} rounds × {result['n_eval_tasks']} tasks)", "",
             "| β | test return | gain over θ (± s.e.) |", "| --- | --- | --- |"]
    for row in rows:
        gain = (f"{row['gain']:+.0f} ± {row['gain_se']:.0f}" if "gain" in row
                and np.isfinite(row["gain_se"]) else row.get("gain", "–"))
        lines.append(f"| {row['beta']:g} | {row['return']:.0f} | {gain} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m kshot_paper.step_sizes", description=__doc__.split(
        "\n\n")[0])
    ap.add_argument("run_dirs", nargs="+", type=Path, help="folders that hold a checkpoint.pt")
    ap.add_argument("--betas", nargs="+", type=float, default=list(DEFAULT_BETAS))
    ap.add_argument("--rounds", type=int, default=2, help="fresh trials per round (default 2)")
    ap.add_argument("--tasks", type=int, default=None,
                    help="evaluation tasks per round (default: the run's n_eval_tasks)")
    ap.add_argument("--json", type=Path, default=None, help="also write the returns here")
    args = ap.parse_args(argv)
    try:
        betas = check_betas(args.betas)
    except ValueError as err:
        ap.error(str(err))
    from kshot_paper.train import code_version

    results = {"code": code_version(), "runs": {}}
    for run_dir in args.run_dirs:
        result = sweep(load_trainer(run_dir, args.tasks), betas, args.rounds)
        results["runs"][str(run_dir)] = result
        print(f"## {run_dir}\n\n{markdown(result)}\n", flush=True)
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
