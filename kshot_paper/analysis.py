"""Measures of the exploration the paper calls interpretable (section 5.2, Fig. 3).

On the 2D navigation task the four goals sit in the four quadrants. A trial episode *heads
into* the quadrant that holds the point of the episode farthest from its start (an episode
that never leaves the zero-reward area, ‖x‖₁ < 0.5, heads nowhere). The exploration of a task
is *structured* when its K trial episodes head into K different quadrants and the test episode
ends in the goal's quadrant.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

ZERO_AREA_L1 = 0.5


def quadrant(xy) -> int:
    """0: (+,+), 1: (−,+), 2: (−,−), 3: (+,−) — the quadrant of the nearest corner goal."""
    x, y = float(xy[0]), float(xy[1])
    if x >= 0:
        return 0 if y >= 0 else 3
    return 1 if y >= 0 else 2


def heads_into(episode_xy: np.ndarray) -> int | None:
    """The quadrant of the point farthest from the episode's start; None if it stayed home."""
    xy = np.asarray(episode_xy, dtype=float)[:, :2]
    if np.abs(xy).sum(axis=1).max() < ZERO_AREA_L1:
        return None
    far = xy[np.argmax(np.linalg.norm(xy - xy[0], axis=1))]
    return quadrant(far)


def exploration_summary(trajectories: list[dict]) -> dict[str, float]:
    """Fractions over the evaluated tasks of a nav2d run's final evaluation.

    ``distinct_trials``: the trials head into pairwise different quadrants; ``test_in_goal``:
    the test episode ends in the goal's quadrant; ``structured``: both.
    """
    distinct, in_goal, both = [], [], []
    for t in trajectories:
        heads = [heads_into(np.asarray(e["obs"])) for e in t["trials"]]
        d = None not in heads and len(set(heads)) == len(heads)
        g = quadrant(np.asarray(t["test"]["obs"])[-1]) == quadrant(t["task"]["goal"])
        distinct.append(d)
        in_goal.append(g)
        both.append(d and g)
    n = max(len(trajectories), 1)
    return {"distinct_trials": sum(distinct) / n, "test_in_goal": sum(in_goal) / n,
            "structured": sum(both) / n, "tasks": len(trajectories)}


def exploration_table(records) -> pd.DataFrame:
    """:func:`exploration_summary` per nav2d record, then the mean per method."""
    rows = [{"method": r.label, "seed": r.config.get("seed"),
             **exploration_summary(r.trajectories)} for r in records if r.trajectories]
    if not rows:
        return pd.DataFrame(columns=["method", "distinct_trials", "test_in_goal", "structured"])
    df = pd.DataFrame(rows)
    return (df.groupby("method")[["distinct_trials", "test_in_goal", "structured", "tasks"]]
              .mean().assign(seeds=df.groupby("method").seed.count()).reset_index())
