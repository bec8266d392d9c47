"""The paper's figures, drawn with seaborn from sacred records (:mod:`kshot_paper.records`).

* :func:`fig2_nav2d_learning_curve` — Fig. 2: test-phase return vs environment steps on the 2D
  navigation task, seeds as a band, the max score as a line, the references beside it.
* :func:`fig3_nav2d_exploration` — Fig. 3: the K trial trajectories and the test trajectory on
  meta-test tasks, the four goals (the task's highlighted), the zero-reward area, the quadrants.
* :func:`fig4_benchmark` — one panel of Fig. 4 for a MuJoCo benchmark (quick preset).
* :func:`fig4_long` — Fig. 4 at 500 k env steps: a panel per MuJoCo benchmark, PEARL's own
  5 seeds as a band, its reimplementation dashed, MAML, ProMP and RL²'s finals as lines and
  the target as a star, beside the methods.
* :func:`adaptation_effect_figure` — not in the paper: the two effects of the adaptation step
  with their 95 % intervals (:mod:`kshot_paper.effects`).
* :func:`critic_check_figure` — not in the paper: Q against the return earned, per seed.
* :func:`behaviour_figure` — Fig. 3 for MuJoCo (not in the paper): per test task, the K
  trials' and the test episode's x-velocity over the episode, one row per method.
"""

from __future__ import annotations

import textwrap
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
import seaborn as sns
from matplotlib.patches import Circle, Polygon

from kshot_paper.envs.nav2d import CORNERS, ZERO_AREA_RADIUS
from kshot_paper.records import (
    METHOD_LABELS,
    SHORT_LABELS,
    Record,
    by_step_size,
    curves,
    off_preset_step_size,
)

TRIAL_COLOURS = sns.color_palette("Set2", 8)
# one colour per method in every figure
METHOD_COLOURS = dict(zip(METHOD_LABELS.values(), sns.color_palette("tab10"), strict=False))


def save(fig, name: str, figures_dir: str | Path = "figures") -> list[Path]:
    """Save ``fig`` as ``figures_dir/name.png`` and ``.pdf``; returns the paths."""
    figures_dir = Path(figures_dir)
    figures_dir.mkdir(parents=True, exist_ok=True)
    paths = [figures_dir / f"{name}.png", figures_dir / f"{name}.pdf"]
    fig.savefig(paths[0], dpi=150, bbox_inches="tight")
    # no creation date: redrawing from the same records gives the same bytes
    fig.savefig(paths[1], bbox_inches="tight", metadata={"CreationDate": None})
    return paths


#: what the lines of every learning-curve figure are (the legend's title)
CURVE_KEY = "line: mean over seeds · band: ±1 std (n ≥ 2) · thin: each seed"


def learning_curves(records: list[Record], ax, metric: str = "test/return"):
    """One colour per method (a run kept at another step size β takes its method's colour,
    dash-dotted): the mean over seeds, a ±1 std band where there are two seeds or more, and
    each seed as a thin line under it; n in the label. The k-th evaluations of a method's
    seeds are drawn at their mean env steps (``curves(align=True)``). No legend: the caller
    places it outside the data (:func:`legend_below`)."""
    df = curves(records, metric, align=True)
    if df.empty:
        ax.text(0.5, 0.5, "no records", ha="center", transform=ax.transAxes)
        return ax
    order = [m for m in METHOD_COLOURS if m in set(df.method)]
    order += sorted(set(df.method) - set(order))
    for method in order:
        part = df[df.method == method]
        colour = METHOD_COLOURS.get(method.split(", β = ")[0], "grey")
        variant = ", β = " in method
        style = "-." if variant else "-"  # without markers, so that the dash-dots show
        for _, seed in part.groupby("run_id"):
            ax.plot(seed.env_steps, seed.value, color=colour, lw=0.6, alpha=0.35, ls=style)
        stats_ = part.groupby("env_steps").value.agg(["mean", "std", "count"])
        n = part.run_id.nunique()
        ax.plot(stats_.index, stats_["mean"], color=colour, lw=1.8, ls=style,
                marker=None if variant else "o", markersize=2.5, label=f"{method} (n = {n})")
        if n > 1:
            ax.fill_between(stats_.index, stats_["mean"] - stats_["std"],
                            stats_["mean"] + stats_["std"], color=colour, alpha=0.15, lw=0)
    ax.set_xlabel("environment steps")
    ax.set_ylabel("test-phase return (meta-test tasks)")
    return ax


def legend_below(ax, fontsize: float = 7.5, ncol: int = 2) -> None:
    """The axes' legend under it, outside the data, titled with what the lines are."""
    ax.legend(fontsize=fontsize, loc="upper center", bbox_to_anchor=(0.5, -0.16), ncol=ncol,
              frameon=False, title=CURVE_KEY, title_fontsize=fontsize)


def fig2_nav2d_learning_curve(records: list[Record], max_score: float):
    sns.set_theme(style="whitegrid")
    fig, ax = plt.subplots(figsize=(7, 5.4))
    learning_curves(records, ax)
    ax.axhline(max_score, color="k", ls="--", lw=1, label=f"max score ({max_score:.2f})")
    ax.axhline(0.9 * max_score, color="grey", ls=":", lw=1, label="90 % of max score")
    legend_below(ax)
    ax.set_title(f"2D navigation, quick preset: K={_k(records)} trials × H={_h(records)} steps")
    fig.tight_layout()
    return fig


def fig3_nav2d_exploration(record: Record, n_tasks: int = 4):
    """Trial trajectories (one colour each) and the test trajectory (black) per meta-test task."""
    sns.set_theme(style="white")
    trajs = (record.trajectories or [])[:n_tasks]
    fig, axes = plt.subplots(1, max(len(trajs), 1), figsize=(3.3 * max(len(trajs), 1), 3.5),
                             squeeze=False)
    for ax, t in zip(axes[0], trajs, strict=False):
        goal = np.asarray(t["task"]["goal"])
        r = ZERO_AREA_RADIUS
        ax.add_patch(Polygon([[r, 0], [0, r], [-r, 0], [0, -r]], closed=True,
                             color="tab:green", alpha=0.25, label="zero-reward area"))
        ax.axhline(0, color="grey", lw=0.6)
        ax.axvline(0, color="grey", lw=0.6)
        for g in np.array(CORNERS):
            hit = np.allclose(g, goal)
            ax.add_patch(Circle(g, 0.25, fill=hit, color="tab:pink", alpha=0.9 if hit else 0.6,
                                lw=2))
        for k, ep in enumerate(t["trials"]):
            xy = np.asarray(ep["obs"])[:, :2]
            ax.plot(xy[:, 0], xy[:, 1], color=TRIAL_COLOURS[k], lw=1.5,
                    label=f"trial {k + 1} (R={ep['return']:.2f})")
        xy = np.asarray(t["test"]["obs"])[:, :2]
        ax.plot(xy[:, 0], xy[:, 1], color="k", lw=2, label=f"test (R={t['test']['return']:.2f})")
        ax.set_xlim(-3, 3)
        ax.set_ylim(-3, 3)
        ax.set_aspect("equal")
        ax.set_title(f"goal {goal.tolist()}", fontsize=9)
        # below the panel: inside it would hide the paths to a lower corner
        ax.legend(fontsize=6, loc="upper center", bbox_to_anchor=(0.5, -0.08), ncol=2,
                  frameon=False)
    fig.suptitle(f"{record.label}: trial phase and test phase on meta-test tasks "
                 f"(run {record.run_id})", fontsize=10)
    fig.tight_layout()
    return fig


def _behaviour_tasks(benchmark: str, tasks: list[dict], n: int) -> list[int]:
    """The tasks a panel row shows: each distinct task once (cheetah_vel: ``n`` spanning the
    velocity range, slowest first)."""
    if benchmark == "cheetah_vel":
        order = np.argsort([t["velocity"] for t in tasks])
        return [int(order[i]) for i in np.unique(np.linspace(0, len(order) - 1, n).round()
                                                 .astype(int))]
    seen, out = [], []
    for i, t in enumerate(tasks):
        if t not in seen:
            seen.append(t)
            out.append(i)
    return out[:n]


def _steps_said(steps: int) -> str:
    """Env steps as the figures say them: in thousands from 1,000 on ("96 k"), else whole."""
    return f"{steps // 1000} k" if steps >= 1000 else str(steps)


def behaviour_figure(records: dict[str, Record | tuple[Record, str]], benchmark: str,
                     steps: str | None = None, n_tasks: int = 4):
    """Fig. 3's view on MuJoCo: one row per method (``records``: label → record), one panel
    per test task, the K trials (one colour each) and the test episode (black) as x-velocity
    over the episode's steps, the task's target marked (the direction's sign as a grey arrow
    and zero line; cheetah_vel's v* as a dashed line). ``steps`` picks the evaluation (its env
    steps in ``behaviour.json``; default: the last one); a row given as ``(record, steps)``
    shows that evaluation (:func:`behaviour_over_training`)."""
    from kshot_paper import behaviour as bh

    sns.set_theme(style="whitegrid")
    given = {label: (v if isinstance(v, tuple) else (v, None)) for label, v in records.items()}
    rows = [(label, rec) for label, (rec, _) in given.items() if rec.behaviour]
    if not rows:
        raise ValueError("no record with behaviour measures (behaviour.json) to draw")
    for rec, at in given.values():
        if at is not None and at not in (rec.behaviour or {}):
            raise ValueError(f"{rec.path} kept no evaluation at {at} env steps; it kept "
                             f"{sorted(rec.behaviour or {}, key=int)}")
    first = rows[0][1].behaviour
    key = given[rows[0][0]][1] or (steps if steps is not None else max(first, key=int))
    picks = _behaviour_tasks(benchmark, first[key]["tasks"], n_tasks)
    fig, axes = plt.subplots(len(rows), len(picks), figsize=(3.4 * len(picks), 2.6 * len(rows)),
                             squeeze=False, sharex=True, sharey=True)
    keys = [given[label][1] or (key if key in rec.behaviour else max(rec.behaviour, key=int))
            for label, rec in rows]
    same = len({int(k) // 1000 for k in keys}) == 1  # else each row says its evaluation's env steps
    for r, (label, rec) in enumerate(rows):
        ev = rec.behaviour[keys[r]]
        if not same and not label.endswith(_steps_said(int(keys[r]))):
            label = f"{label}, {_steps_said(int(keys[r]))}"
        v = bh.decode(ev["x_velocity"])
        for c, i in enumerate(picks):
            ax, task = axes[r, c], ev["tasks"][i]
            ax.axhline(0, color="grey", lw=0.6)
            if benchmark == "cheetah_vel":
                ax.axhline(task["velocity"], color="grey", ls="--", lw=1.2, label="v*")
                name = f"v* = {task['velocity']:.2f}"
            else:
                sign = bh._direction(task)
                ax.annotate("", xy=(0.06, 0.5 + 0.3 * sign), xytext=(0.06, 0.5),
                            xycoords="axes fraction",
                            arrowprops={"arrowstyle": "->", "color": "grey", "lw": 1.5})
                name = f"direction {'+' if sign > 0 else '−'}"
            for k in range(v.shape[1] - 1):
                ax.plot(v[i, k], color=TRIAL_COLOURS[k], lw=1.0, label=f"trial {k + 1}")
            ax.plot(v[i, -1], color="k", lw=1.6, label="test episode (θ′; the references: θ)")
            for k in range(v.shape[1]):  # an episode that ended early (Ant: unhealthy): ×
                ran = np.flatnonzero(~np.isnan(v[i, k]))
                if len(ran) and ran[-1] < v.shape[2] - 1:
                    ax.plot(ran[-1], v[i, k, ran[-1]], "x", ms=6, mew=1.5,
                            color="k" if k == v.shape[1] - 1 else TRIAL_COLOURS[k],
                            label="episode ended early")
            title = f"{label}: {name}"
            ax.set_title(title if len(title) <= 48 else f"{label}\n{name}", fontsize=9)
            if c == 0:
                ax.set_ylabel("x-velocity (m/s)")
            if r == len(rows) - 1:
                ax.set_xlabel("step of the episode")
    said = {}  # each label once, from whichever panel has it (an early end: few panels)
    for ax in axes.flat:
        for handle, text in zip(*ax.get_legend_handles_labels(), strict=True):
            said.setdefault(text, handle)
    if "episode ended early" in said:  # in the legend in no episode's colour
        said["episode ended early"] = plt.Line2D([], [], color="grey", marker="x", ls="",
                                                 ms=6, mew=1.5)
    labels, handles = list(said), list(said.values())
    fig.legend(handles, labels, loc="lower center", ncol=len(labels), fontsize=8,
               frameon=False, bbox_to_anchor=(0.5, -0.02))
    when = (f"evaluation at {_steps_said(int(key))} env steps" if same
            else "env steps per row")
    fig.suptitle(f"{benchmark}: what the K trials and the test episode do ({when})",
                 fontsize=10)
    height = fig.get_size_inches()[1]  # the legend and the title keep their inches
    fig.tight_layout(rect=(0, 0.45 / height, 1, 1 - 0.35 / height))
    return fig


#: the behaviour figure's rows (config ``method``, ``adaptation``): the method, context only
#: and the told-task reference
BEHAVIOUR_METHODS = (("kshot", "reparam"), ("kshot", "none"), ("oracle", "none"))


def behaviour_over_training(record: Record, label: str) -> dict[str, tuple[Record, str]]:
    """:func:`behaviour_figure`'s rows for one run over its training: a row per evaluation its
    ``behaviour.json`` kept (the first past each milestone and the final one), earliest first,
    labelled ``label`` and the evaluation's env steps."""
    if not record.behaviour:
        raise ValueError(f"{record.path} keeps no behaviour.json")
    return {f"{label}, {_steps_said(int(k))}": (record, k)
            for k in sorted(record.behaviour, key=int)}


def training_behaviour_figures(records: dict[str, list[Record]], figures_dir: str | Path,
                               suffix: str = "_long") -> list[Path]:
    """Per benchmark (``records``: benchmark → its records), ``behaviour_<benchmark><suffix>``:
    the method's (K-shot, eq. 17) trials and test episodes at each evaluation its run kept
    (:func:`behaviour_over_training`), from its lowest seed at the preset's step size, else, if
    only off-preset runs kept them, the lowest seed of those, its β in the label. Benchmarks
    whose method records keep no behaviour are skipped; returns the files written."""
    written: list[Path] = []
    for benchmark, recs in records.items():
        mine = [r for r in recs if r.behaviour
                and (r.config.get("method"), r.config.get("adaptation")) == ("kshot", "reparam")
                and r.config.get("outer_estimator", "critic") == "critic"]
        if not mine:
            continue
        rec = min(mine, key=lambda r: (off_preset_step_size(r.config) is not None,
                                       r.config.get("seed", 0)))
        beta = off_preset_step_size(rec.config)
        label = SHORT_LABELS[("kshot", "reparam")] + (
            f", β = {beta:g} (off preset)" if beta is not None else "") + (
            f", seed {rec.config.get('seed')}")
        fig = behaviour_figure(behaviour_over_training(rec, label), benchmark,
                               n_tasks=4 if benchmark == "cheetah_vel" else 2)
        written += save(fig, f"behaviour_{benchmark}{suffix}", figures_dir)
        plt.close(fig)
    return written


def behaviour_rows(records: list[Record]) -> dict[str, Record]:
    """The behaviour figure's rows from one benchmark's records: for each of
    :data:`BEHAVIOUR_METHODS`, its lowest seed at the preset's step size that kept
    ``behaviour.json``, labelled with the method's short name and the seed."""
    rows = {}
    for key in BEHAVIOUR_METHODS:
        mine = [r for r in records if r.behaviour
                and (r.config.get("method"), r.config.get("adaptation")) == key
                and r.config.get("outer_estimator", "critic") == "critic"
                and off_preset_step_size(r.config) is None]
        if mine:
            rec = min(mine, key=lambda r: r.config.get("seed", 0))
            rows[f"{SHORT_LABELS[key]}, seed {rec.config.get('seed')}"] = rec
    return rows


def fig4_benchmark(records: list[Record], benchmark: str):
    sns.set_theme(style="whitegrid")
    fig, ax = plt.subplots(figsize=(7, 5.4))
    learning_curves(records, ax)
    k, h = _k(records), _h(records)
    preset = records[0].config.get("preset") if records else None
    ax.set_title(f"{benchmark}, {preset} preset: K={k} trials × H={h} steps "
                 f"({k * h} adaptation steps per task)", fontsize=10)
    legend_below(ax)
    fig.tight_layout()
    return fig


PEARL_CAPTION = ("PEARL's own logs: the 5 runs behind PEARL's Fig. 3 (Rakelly et al., 2019), "
                 "mean ± std; MAML (TRPO), ProMP, RL²: their final returns in the same archive, "
                 "after the env steps their labels give. PEARL (dashed): a reimplementation's "
                 "single seed; its return is the mean of 5 episodes after 2 exploration episodes "
                 "(ant-dir: two random directions). ★: the target, PEARL's 5-seed mean at the "
                 "last budget.")
#: colours of the published baselines' lines, apart from the methods'
BASELINE_COLOURS = {"maml": "tab:brown", "promp": "tab:olive", "rl2": "tab:cyan"}


def _references(ax, bench: str, budget: float) -> None:
    """PEARL's own 5 seeds (mean and band) up to ``budget`` env steps, the reimplementation's
    seed (thin, dashed), the published baselines' finals as horizontal lines and the target
    (PEARL's mean at ``budget``) as a star."""
    from kshot_paper.budgets import (
        PEARL_LABEL,
        baseline_finals,
        pearl_curve,
        pearl_logs_band,
        whole_number,
    )

    grid, mean, sd, n = pearl_logs_band(bench, budget, points=60)
    ax.plot(grid, mean, color="grey", lw=2.2, label=f"PEARL's own logs (mean ± std, n = {n})")
    ax.fill_between(grid, mean - sd, mean + sd, color="grey", alpha=0.18, lw=0)
    x35f = pearl_curve(bench)
    x35f = x35f[x35f.env_steps <= budget * 1.02]
    ax.plot(x35f.env_steps, x35f.eval_return, "k--", lw=0.8, label=PEARL_LABEL)
    for row in baseline_finals(bench).itertuples():
        ax.axhline(row.final, color=BASELINE_COLOURS[row.method], ls="-.", lw=1.1,
                   label=f"{row.name} final after {row.env_steps / 1e6:.0f} M env steps "
                         f"(n = {row.n}): {whole_number(row.final)}")
    ax.plot([grid[-1]], [mean[-1]], marker="*", ms=13, color="black", ls="none",
            label=f"target: PEARL at {grid[-1] / 1000:.0f} k ({whole_number(mean[-1])})")


def fig4_long(records_by_benchmark: dict[str, list[Record]]):
    """One panel per MuJoCo benchmark at the preset's budget: every method's test-phase return
    (mean ± std band over seeds), the method's unadapted θ from the same context (dotted; its
    runs at the preset's step size where there are any, else those at one other step size),
    and the references (:func:`_references`: PEARL's own logs, its reimplementation, the
    published baselines' finals, the target)."""
    sns.set_theme(style="whitegrid")
    benches = [b for b in ("cheetah_dir", "cheetah_vel", "ant_dir") if b in records_by_benchmark]
    fig, axes = plt.subplots(1, max(len(benches), 1), figsize=(5.4 * max(len(benches), 1), 7.4),
                             squeeze=False)
    for ax, bench in zip(axes[0], benches, strict=False):
        records = records_by_benchmark[bench]
        learning_curves(records, ax)
        method = [r for r in records if (r.config.get("method"), r.config.get("adaptation"))
                  == FIG3_METHODS["kshot"]]
        # θ of the runs at the preset's step size; without them, of one kept step size (the
        # smallest), never a mean across step sizes
        groups = by_step_size(method)
        beta = None if None in groups else min(groups, default=None)
        un = curves(groups.get(beta, []), "test/return_unadapted", align=True)
        if not un.empty:
            mean = un.groupby("env_steps").value.mean()
            ax.plot(mean.index, mean.values, ls=":", lw=1.3,
                    color=METHOD_COLOURS[METHOD_LABELS[("kshot", "reparam")]],
                    label="K-shot" + ("" if beta is None else f", β = {beta:g}")
                    + f": θ before the step (mean, n = {un.run_id.nunique()})")
        # the preset's budget (a run ends with the iteration that passes it)
        budget = (records[0].config.get("max_env_steps")
                  or max(r.info.get("env_steps", 0) for r in records))
        _references(ax, bench, budget)
        preset = records[0].config.get("preset")
        ax.set_title(f"{bench}, {preset} preset ({budget / 1000:.0f} k env steps): "
                     f"K={_k(records)} × H={_h(records)} adaptation steps", fontsize=9)
        legend_below(ax, fontsize=6.5, ncol=1)
    fig.text(0.01, 0.005, textwrap.fill(PEARL_CAPTION, 190), fontsize=7.5, ha="left")
    fig.tight_layout(rect=(0, 0.03, 1, 1))
    return fig


def adaptation_effect_figure(effects_df, budgets: dict[str, str] | None = None):
    """Each benchmark's two effects (rows of :func:`kshot_paper.effects.adaptation_effects`)
    as a point with its seed-level 95 % interval (and the permutation p where there is one),
    next to the line of no effect: a row per benchmark (each on its own return scale, labelled
    with its budget from ``budgets``: benchmark → words), a column per effect. The numbers
    sit above each panel, clear of the zero line; a panel without records is left blank."""
    sns.set_theme(style="whitegrid")
    kinds = list(dict.fromkeys(effects_df.effect))
    benches = list(dict.fromkeys(effects_df.benchmark))
    budgets = budgets or {}
    fig, axes = plt.subplots(max(len(benches), 1), max(len(kinds), 1), squeeze=False,
                             figsize=(4.8 * max(len(kinds), 1), 1.45 * max(len(benches), 1) + 0.8))
    for i, bench in enumerate(benches):
        for j, kind in enumerate(kinds):
            ax = axes[i][j]
            row = effects_df[(effects_df.benchmark == bench) & (effects_df.effect == kind)]
            head = f"{kind}, 95 % t interval over seeds\n" if i == 0 else ""
            if j == 0:
                budget = budgets.get(bench.split(",")[0])
                ax.set_ylabel(bench + (f"\n{budget}" if budget else ""), rotation=0,
                              ha="right", va="center", fontsize=9)
            if row.empty:  # e.g. context only has no step size: nothing to compare
                ax.set_title(head + ("not compared: context only has no step size"
                                     if "β" in bench else "no records"), fontsize=7.5)
                ax.set_xticks([])
                ax.set_yticks([])
                for side in ax.spines.values():
                    side.set_visible(False)
                continue
            ax.axvline(0, color="k", lw=0.8)
            ax.set_yticks([])
            r = row.iloc[0]
            lo, hi = r["low"], r["high"]
            err = [[max(r["mean"] - lo, 0)], [max(hi - r["mean"], 0)]] if np.isfinite(lo) \
                else None
            ax.errorbar([r["mean"]], [0], xerr=err, fmt="o", capsize=4, color="tab:blue")
            # a side with one seed has no spread: say so instead of "[nan, nan]"
            span = f"[{lo:+.3g}, {hi:+.3g}]" if err is not None else "(no interval: one seed)"
            p = r.get("p")
            tail = f", permutation p = {p:.2f}" if p is not None and np.isfinite(p) else ""
            seeds = "seed" if str(r["n"]) == "1" else "seeds"
            ax.set_title(f"{head}{r['mean']:+.3g} {span}, n = {r['n']} {seeds}{tail}",
                         fontsize=7.5)
            ax.set_ylim(-1, 1)
    for ax in axes[-1]:
        ax.set_xlabel("test-phase return difference")
    fig.tight_layout()
    return fig


def critic_check_figure(records: list[Record], window: int = 25, title: str | None = None):
    """The critic check of each seed: Q of the actions taken on the test states
    (``critic/q_test``) against the soft return they earned (``critic/return_test``), and the
    test-phase return on the meta-test tasks. A Q that climbs away from the return is the
    critic being exploited. Curves are running means over ``window`` iterations."""
    sns.set_theme(style="whitegrid")
    fig, (left, right) = plt.subplots(1, 2, figsize=(11, 4))
    colours = sns.color_palette("tab10")
    for k, rec in enumerate(sorted(records, key=lambda r: r.config.get("seed", 0))):
        q, ret = rec.metric("critic/q_test"), rec.metric("critic/return_test")
        if q.empty:
            continue
        seed, c = rec.config.get("seed"), colours[k % len(colours)]
        smooth = {"min_periods": 1, "window": window}
        left.plot(q.step, q.value.rolling(**smooth).mean(), color=c, label=f"seed {seed}: Q")
        left.plot(ret.step, ret.value.rolling(**smooth).mean(), color=c, ls="--",
                  label=f"seed {seed}: soft return")
        ev = rec.metric("test/return")
        right.plot(ev.step, ev.value, color=c, marker="o", markersize=3, label=f"seed {seed}")
    left.set_xlabel("environment steps")
    left.set_ylabel("scaled reward units, mean over test states")
    left.set_title("critic check: Q of the taken actions vs the return earned", fontsize=10)
    left.legend(fontsize=7, ncol=2)
    right.set_xlabel("environment steps")
    right.set_ylabel("test-phase return (meta-test tasks)")
    right.set_title(title or (records[0].label if records else ""), fontsize=10)
    right.legend(fontsize=7)
    fig.tight_layout()
    return fig


def _k(records):
    return records[0].config.get("trials") if records else "?"


def _h(records):
    return records[0].config.get("horizon") if records else "?"


FIG3_METHODS = {"kshot": ("kshot", "reparam"), "context_only": ("kshot", "none"),
                "score": ("kshot", "score")}


def draw_figures(benchmark: str, records: list[Record], figures_dir: str | Path,
                 max_score: float | None = None) -> list[Path]:
    """Every figure of one benchmark from its records; returns the files written.

    nav2d: Fig. 2, one Fig. 3 per method in :data:`FIG3_METHODS` that has a record (drawn
    from its lowest seed), and the method's critic check where its records log one; MuJoCo:
    its Fig. 4 panel (``fig4_<benchmark>_long`` / ``_strong`` for those presets' records) and,
    where the records keep ``behaviour.json``, ``behaviour_<benchmark>`` (same suffix; rows:
    :func:`behaviour_rows`).
    """
    written: list[Path] = []
    if not records:
        return written
    if benchmark == "nav2d":
        if max_score is None:
            raise ValueError("nav2d's Fig. 2 needs max_score (kshot_paper.envs.nav2d)")
        written += save(fig2_nav2d_learning_curve(records, max_score),
                        "fig2_nav2d_learning_curve", figures_dir)
        for suffix, key in FIG3_METHODS.items():
            mine = [r for r in records
                    if (r.config.get("method"), r.config.get("adaptation")) == key
                    and r.trajectories]
            if mine:
                rec = min(mine, key=lambda r: r.config.get("seed", 0))
                name = "fig3_nav2d_exploration" + ("" if suffix == "kshot" else f"_{suffix}")
                written += save(fig3_nav2d_exploration(rec), name, figures_dir)
        checked = [r for r in records
                   if (r.config.get("method"), r.config.get("adaptation")) == FIG3_METHODS["kshot"]
                   and not r.metric("critic/q_test").empty]
        if checked:
            written += save(critic_check_figure(checked), "nav2d_critic_check", figures_dir)
    else:
        preset = records[0].config.get("preset")  # the quick panels keep their plain names
        suffix = f"_{preset}" if preset in ("long", "strong") else ""
        written += save(fig4_benchmark(records, benchmark), f"fig4_{benchmark}{suffix}",
                        figures_dir)
        rows = behaviour_rows(records)
        if rows:
            written += save(behaviour_figure(rows, benchmark,
                                             n_tasks=4 if benchmark == "cheetah_vel" else 2),
                            f"behaviour_{benchmark}{suffix}", figures_dir)
    plt.close("all")
    return written


def bias_analysis_figure(n_sweep, sigma_df, meta_df, analytic_paper: float | None = None):
    """Four panels: estimate vs N, variance vs N, bias vs σ, meta-gradient error vs N."""
    sns.set_theme(style="whitegrid")
    fig, axes = plt.subplots(2, 2, figsize=(11, 8))
    ax = axes[0, 0]
    for name, df in n_sweep.groupby("estimator"):
        line, = ax.plot(df.N, df["mean"], marker="o", label=name)
        ax.fill_between(df.N, df["mean"] - df.ci95, df["mean"] + df.ci95, alpha=0.25,
                        color=line.get_color())
    ax.axhline(n_sweep.analytic.iloc[0], color="k", ls="--", label="(13) analytic (true Hessian)")
    if analytic_paper is not None:
        ax.axhline(analytic_paper, color="grey", ls=":", label="(13) as printed")
    ax.set_xscale("log")
    ax.set_xlabel("samples N")
    ax.set_ylabel("second-order term ∇²_θ J")
    ax.set_title("mean of the N-sample estimate (95 % interval)")
    ax.legend(fontsize=8)
    ax = axes[0, 1]
    sns.lineplot(data=n_sweep, x="N", y="variance", hue="estimator", marker="o", ax=ax)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_title("variance of one N-sample estimate")
    ax = axes[1, 0]
    for name, df in sigma_df.groupby("estimator"):
        ax.errorbar(df.sigma, df.bias, yerr=df.ci95, marker="o", capsize=3, label=name)
    closed = sigma_df.drop_duplicates("sigma")
    ax.plot(closed.sigma, closed.closed_form_bias_14, "k--", label="closed-form bias of (14)")
    ax.axhline(0, color="grey", lw=0.8)
    ax.set_xscale("log")
    ax.set_yscale("symlog", linthresh=0.1)
    ax.set_xlabel("policy σ")
    ax.set_ylabel("bias vs (13)")
    ax.set_title("bias as a function of σ")
    ax.legend(fontsize=8)
    ax = axes[1, 1]
    for name, df in meta_df.groupby("step"):
        ax.errorbar(df.N, df.error, yerr=df.ci95, marker="o", capsize=3, label=name)
    ax.axhline(0, color="k", ls="--", lw=1, label="true meta-gradient (eq. 4)")
    ax.set_xscale("log")
    ax.set_xlabel("samples N in the adaptation step")
    ax.set_ylabel("meta-gradient error")
    ax.set_title("one adaptation step: error of ∇_θ J_out(θ')")
    ax.legend(fontsize=8)
    fig.tight_layout()
    return fig
