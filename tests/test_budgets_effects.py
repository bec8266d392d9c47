"""Returns at env-step budgets beside PEARL, and the adaptation step's effects with intervals."""

from pathlib import Path

import matplotlib
import numpy as np
import pandas as pd
import pytest

from kshot_paper import budgets, config, effects, plots
from kshot_paper.records import Record

matplotlib.use("Agg")


def fake_record(method, adaptation, seed, steps, adapted, unadapted=None, bench="cheetah_dir"):
    rows = [("test/return", s, v) for s, v in zip(steps, adapted, strict=True)]
    if unadapted is not None:
        rows += [("test/return_unadapted", s, v) for s, v in zip(steps, unadapted, strict=True)]
    cfg = {"benchmark": bench, "method": method, "adaptation": adaptation, "seed": seed,
           "trials": 2, "horizon": 200}
    info = {"final_eval": {"test/return": adapted[-1]}, "env_steps": steps[-1]}
    return Record(Path(f"{method}-{adaptation}-{seed}"), cfg, info, "COMPLETED",
                  pd.DataFrame(rows, columns=["name", "step", "value"]), None)


def test_a_curve_is_interpolated_between_evaluations_and_never_extrapolated():
    assert budgets.at_steps([0, 100, 200], [0.0, 10.0, 30.0], 150) == pytest.approx(20.0)
    assert budgets.at_steps([0, 100], [1.0, 3.0], 100) == 3.0
    assert np.isnan(budgets.at_steps([0, 100], [1.0, 3.0], 101))
    assert np.isnan(budgets.at_steps([], [], 5))


@pytest.mark.parametrize("bench,expected", [
    ("cheetah_dir", (601, 897, 1077)),  # the values the anchor's provenance note lists
    ("ant_dir", (183, 463, 672)),
])
def test_pearl_values_at_the_budgets_match_the_published_reference(bench, expected):
    got = [budgets.pearl_at(bench, b) for b in budgets.BUDGETS]
    assert got == pytest.approx(expected, abs=0.6)


def test_pearl_cheetah_vel_starts_after_100k_and_other_benchmarks_are_refused():
    assert np.isnan(budgets.pearl_at("cheetah_vel", 100_000))
    assert budgets.pearl_at("cheetah_vel", 500_000) == pytest.approx(-41.9, abs=0.05)
    with pytest.raises(ValueError, match="nav2d"):
        budgets.pearl_curve("nav2d")


def test_budget_table_gives_mean_std_over_seeds_and_pearl_in_the_same_table():
    steps = [0, 200_000, 400_000, 600_000]
    recs = [fake_record("kshot", "reparam", 1, steps, [0.0, 200.0, 400.0, 600.0]),
            fake_record("kshot", "reparam", 2, steps, [0.0, 400.0, 800.0, 1200.0])]
    table = budgets.budget_table(recs)
    row = table.iloc[0]
    # at 100 k: 100 and 200 -> mean 150, sample std 71; at 500 k: 500 and 1000
    assert row["100 k"] == "150 ± 71" and row["500 k"] == "750 ± 354"
    assert row["per seed (last budget)"] == "500, 1000"
    assert table.iloc[-1]["method"] == budgets.PEARL_LABEL and table.iloc[-1]["500 k"] == "1077"


def test_a_constant_paired_difference_has_that_mean_and_a_point_interval():
    steps = list(range(0, 100, 10))
    recs = [fake_record("kshot", "reparam", s, steps, [v + 3.0 for v in range(10)],
                        list(map(float, range(10)))) for s in (1, 2)]
    eff = effects.within_run_effect(recs, last=4)
    assert eff["mean"] == 3.0 and eff["low"] == eff["high"] == 3.0 and eff["n"] == 2


def test_the_within_run_interval_is_a_t_interval_over_seed_means_not_over_evaluations():
    """Seeds whose last evaluations average 1, 2 and 3: mean 2, half-width t(0.975, 2)·1/√3;
    however many evaluations a seed has, n is the number of seeds (before, 5 autocorrelated
    evaluations a seed were pooled as independent pairs)."""
    steps = list(range(50))
    recs = [fake_record("kshot", "reparam", s, steps, [float(s) + (k % 2 - 0.5) for k in steps],
                        [0.0] * 50) for s in (1, 2, 3)]
    for last in (4, 50):
        eff = effects.within_run_effect(recs, last=last)
        half = 4.302652729911275 / np.sqrt(3)
        assert eff["n"] == 3 and eff["mean"] == pytest.approx(2.0)
        assert (eff["low"], eff["high"]) == (pytest.approx(2 - half), pytest.approx(2 + half))
    assert np.isnan(effects.within_run_effect(recs[:1])["low"])  # one seed: no interval


def test_the_permutation_p_is_exact_over_every_split_of_the_seeds():
    assert effects.permutation_p([4.0, 5, 6], [1.0, 2, 3]) == pytest.approx(0.1)  # 2 of 20
    assert effects.permutation_p([1.0, 2, 3], [1.0, 2, 3]) == 1.0
    assert effects.permutation_p([5.0, 1, 3], [2.0, 4, 6]) == pytest.approx(0.7)  # 14 of 20


def test_the_committed_cheetah_vel_runs_give_the_seed_level_numbers():
    """Method − context only on cheetah_vel at 500 k (3 + 3 seeds): the bootstrap's
    [+3, +55] was too narrow; Welch's interval holds 0 and the permutation p is 0.1."""
    from kshot_paper.records import load_records

    root = Path(__file__).resolve().parents[1] / "records" / "long" / "cheetah_vel"
    df = effects.adaptation_effects(load_records(root))
    row = df[df.effect == "method − context only (final)"].iloc[0]
    assert row["n"] == "3 vs 3" and row["low"] < 0 < row["high"]
    assert row["low"] == pytest.approx(-39, abs=3) and row["high"] == pytest.approx(87, abs=3)
    assert row["p"] == pytest.approx(0.1)


def test_method_minus_context_only_uses_final_returns_and_needs_two_seeds_each():
    steps = [0, 10]
    method = [fake_record("kshot", "reparam", s, steps, [0.0, v]) for s, v in
              ((1, 10.0), (2, 12.0), (3, 14.0))]
    ctx = [fake_record("kshot", "none", s, steps, [0.0, v]) for s, v in ((1, 1.0), (2, 3.0))]
    eff = effects.method_vs_context_only(method, ctx)
    assert eff["mean"] == pytest.approx(12.0 - 2.0)
    # Welch: se² = 4/3 + 2/2, df = (7/3)² / ((4/3)²/2 + 1) ≈ 1.95
    assert (eff["low"], eff["high"]) == (pytest.approx(5.0245, abs=1e-3),
                                         pytest.approx(14.9755, abs=1e-3))
    assert eff["p"] == pytest.approx(0.1)  # the observed split is the most extreme of 10
    one = effects.method_vs_context_only(method, ctx[:1])
    assert one["mean"] == pytest.approx(11.0) and np.isnan(one["low"])


def test_adaptation_effects_picks_the_method_and_context_only_runs():
    steps = [0, 10]
    recs = [fake_record("kshot", "reparam", 1, steps, [0.0, 5.0], [0.0, 4.0]),
            fake_record("kshot", "reparam", 2, steps, [0.0, 7.0], [0.0, 7.0]),
            fake_record("kshot", "none", 1, steps, [0.0, 1.0], [0.0, 1.0]),
            fake_record("oracle", "none", 1, steps, [0.0, 99.0], [0.0, 0.0])]
    df = effects.adaptation_effects(recs, last=1)
    assert list(df.effect) == ["θ' − θ (same run)", "method − context only (final)"]
    assert df.iloc[0]["mean"] == pytest.approx(0.5) and df.iloc[0]["seeds"] == 2
    assert df.iloc[1]["mean"] == pytest.approx(6.0 - 1.0)


def test_long_figure_draws_pearl_dashed_and_theta_dotted_per_benchmark(tmp_path):
    steps = [12_000 * k for k in range(1, 6)]
    recs = {b: [fake_record("kshot", "reparam", 1, steps, [1.0, 2, 3, 4, 5], [1.0, 2, 2, 3, 4],
                            bench=b),
                fake_record("random", "none", 1, steps, [0.0] * 5, bench=b)]
            for b in ("cheetah_dir", "ant_dir")}
    fig = plots.fig4_long(recs)
    assert len(fig.axes) == 2
    for ax in fig.axes:
        labels = {line.get_label(): line for line in ax.get_lines()}
        assert labels[budgets.PEARL_LABEL].get_linestyle() == "--"
        assert labels["K-shot: θ before the step (mean, n = 1)"].get_linestyle() == ":"
        # one seed: its mean line with n in the label, its thin line, and no band (the one
        # band is PEARL's own 5 seeds)
        assert "K-shot (reparam, eq. 17) (n = 1)" in labels and len(ax.collections) == 1
        assert max(labels[budgets.PEARL_LABEL].get_xdata()) <= steps[-1] * 1.02
        bench = ax.get_title().split(",")[0]
        grid, mean, _, n = budgets.pearl_logs_band(bench, steps[-1], points=60)
        own = labels[f"PEARL's own logs (mean ± std, n = {n})"]
        assert list(own.get_xdata()) == list(grid) and max(grid) == steps[-1]
        (star,) = [ln for ln in ax.get_lines() if ln.get_marker() == "*"]
        assert (star.get_xdata()[0], star.get_ydata()[0]) == (steps[-1], mean[-1])
        for row in budgets.baseline_finals(bench).itertuples():
            (line,) = [ln for ln in ax.get_lines() if ln.get_label().startswith(row.name)]
            assert list(line.get_ydata()) == [row.final, row.final]
            assert f"after {row.env_steps / 1e6:.0f} M env steps (n = {row.n})" in \
                line.get_label()
    effs = pd.concat([effects.adaptation_effects(v) for v in recs.values()])
    paths = plots.save(plots.adaptation_effect_figure(effs), "effects", tmp_path)
    assert all(p.stat().st_size > 0 for p in paths)


def test_the_published_baselines_finals_and_pearls_band_reduce_each_run_as_said(tmp_path):
    """On constructed logs: a baseline's final is the mean over runs of each run's last
    logged return (whatever the order of the rows), PEARL's band the mean and the ddof-1 std
    over runs of each run interpolated on the grid."""
    rows = [("maml", "cheetah_dir", "a", 20, 3.0), ("maml", "cheetah_dir", "a", 10, 100.0),
            ("maml", "cheetah_dir", "b", 30, 5.0), ("promp", "cheetah_dir", "c", 7, -2.0),
            ("rl2", "cheetah_dir", "d", 9, 1.0),
            ("pearl", "cheetah_dir", "p1", 0, 0.0), ("pearl", "cheetah_dir", "p1", 10, 10.0),
            ("pearl", "cheetah_dir", "p2", 0, 2.0), ("pearl", "cheetah_dir", "p2", 10, 4.0)]
    path = tmp_path / "logs.csv"
    pd.DataFrame(rows, columns=["method", "benchmark", "run", "env_steps", "return"]).to_csv(
        path, index=False)
    finals = budgets.baseline_finals("cheetah_dir", path=path).set_index("method")
    assert finals.loc["maml", "final"] == pytest.approx(4.0)  # runs a (3.0) and b (5.0)
    assert (finals.loc["maml", "n"], finals.loc["maml", "env_steps"]) == (2, 30)
    assert finals.loc["promp", "final"] == -2.0 and finals.loc["rl2", "name"] == "RL²"
    grid, mean, sd, n = budgets.pearl_logs_band("cheetah_dir", top=5, points=2, path=path)
    assert list(grid) == [0.0, 5.0] and n == 2
    assert list(mean) == pytest.approx([1.0, 4.0])  # (0 + 2) / 2, (5 + 3) / 2
    assert list(sd) == pytest.approx([np.sqrt(2), np.sqrt(2)])
    with pytest.raises(ValueError, match="nav2d.*has no PEARL logs"):
        budgets.baseline_finals("nav2d", path=path)


def test_the_effects_figure_says_when_one_side_has_a_single_seed_instead_of_printing_nan():
    steps = [0, 10]
    recs = [fake_record("kshot", "reparam", 1, steps, [1.0, 3.0], [1.0, 2.0]),
            fake_record("kshot", "reparam", 2, steps, [1.0, 5.0], [1.0, 4.0]),
            fake_record("kshot", "none", 1, steps, [1.0, 2.0])]
    df = effects.adaptation_effects(recs, last=1)
    fig = plots.adaptation_effect_figure(df)
    texts = [ax.get_title().split("\n")[-1] for ax in fig.axes]  # above the panels
    assert not any("nan" in s for s in texts), texts
    assert any(s.startswith("+2 (no interval: one seed), n = 2 vs 1") for s in texts), texts
    assert any(s.startswith("+1 [") for s in texts), texts  # θ' − θ has two seeds


def test_runs_at_another_step_size_get_their_own_effect_row_and_theta_line():
    steps = [0, 10]

    def at(beta, seed, adapted, unadapted):
        rec = fake_record("kshot", "reparam", seed, steps, adapted, unadapted)
        rec.config.update(preset="long", inner_lr=beta)
        return rec

    now = config.preset_inner_lr("cheetah_dir", "long", "reparam")
    recs = [at(now, 1, [0.0, 5.0], [0.0, 4.0]), at(0.1, 1, [0.0, 2.0], [0.0, 9.0]),
            fake_record("kshot", "none", 1, steps, [0.0, 1.0], [0.0, 1.0])]
    recs[2].config["preset"] = "long"
    df = effects.adaptation_effects(recs, last=1)
    assert list(zip(df.benchmark, df.effect, strict=True)) == [
        ("cheetah_dir", "θ' − θ (same run)"), ("cheetah_dir", "method − context only (final)"),
        ("cheetah_dir, β = 0.1", "θ' − θ (same run)")]
    assert list(df["mean"]) == pytest.approx([1.0, 4.0, -7.0])  # never pooled across β
    only_old = effects.adaptation_effects(recs[1:], last=1)
    assert list(only_old.benchmark) == ["cheetah_dir, β = 0.1"]
    fig = plots.adaptation_effect_figure(df)  # the off-preset row's empty panel says why
    assert fig.axes[3].get_title() == "not compared: context only has no step size"

    fig = plots.fig4_long({"cheetah_dir": recs})
    lines = {ln.get_label(): ln for ln in fig.axes[0].get_lines()}
    variant, own = lines["K-shot (reparam, eq. 17), β = 0.1 (n = 1)"], lines[
        "K-shot (reparam, eq. 17) (n = 1)"]
    assert variant.get_color() == own.get_color()  # one colour per method, a style per variant
    assert (variant.get_linestyle(), variant.get_marker()) == ("-.", "None")
    assert (own.get_linestyle(), own.get_marker()) == ("-", "o")
    theta = [ln for ln in fig.axes[0].get_lines() if ln.get_linestyle() == ":"]
    assert [ln.get_label() for ln in theta] == ["K-shot: θ before the step (mean, n = 1)"]
    assert list(theta[0].get_ydata()) == [0.0, 4.0]  # the preset's run alone, not a mean
    fig = plots.fig4_long({"cheetah_dir": recs[1:]})
    theta = [ln for ln in fig.axes[0].get_lines() if ln.get_linestyle() == ":"]
    assert [ln.get_label() for ln in theta] == ["K-shot, β = 0.1: θ before the step (mean, n = 1)"]


def test_two_records_of_one_config_are_one_seed_and_the_table_says_so():
    """A run resumed twice leaves two COMPLETED records of one config: counted once, with a
    warning naming both; a record without the metric does not count towards ×n."""
    from kshot_paper.records import DuplicateRecordsWarning

    steps = [0, 250_000, 500_000]

    def run(seed, values):
        rec = fake_record("kshot", "reparam", seed, steps[:len(values)], values)
        rec.config.update(preset="long", inner_lr=config.preset_inner_lr("cheetah_dir", "long",
                                                                        "reparam"))
        return rec

    first, twin, other = run(1, [0.0, 200.0, 400.0]), run(1, [0.0, 300.0, 900.0]), \
        run(2, [0.0, 400.0, 800.0])
    twin.path = Path("resumed-again")
    twin.config["resume"] = "somewhere/1"  # a resume's own keys do not make it another seed
    with pytest.warns(DuplicateRecordsWarning, match="1 duplicate record.*resumed-again"):
        rows = budgets.readme_rows("cheetah_dir", [first, twin, other])
    assert rows[0][1].endswith("×2") and rows[0][4] == "600 ± 283"  # 400 and 800, not 900
    with pytest.warns(DuplicateRecordsWarning):
        table = budgets.budget_table([first, twin, other])
    assert table.iloc[0]["seeds"] == 2
    empty = run(3, [0.0])
    empty.metrics = empty.metrics.iloc[0:0]  # a record whose metrics were lost
    rows = budgets.readme_rows("cheetah_dir", [first, other, empty])
    assert rows[0][1].endswith("×2")  # was ×3 over two values


def test_readme_rows_keep_step_sizes_apart_and_give_theta_only_where_a_step_is_taken():
    steps = [0, 250_000, 500_000]
    now = config.preset_inner_lr("cheetah_dir", "long", "reparam")

    def run(method, adaptation, seed, adapted, unadapted=None, beta=None):
        rec = fake_record(method, adaptation, seed, steps, adapted, unadapted)
        rec.config["preset"] = "long"
        if beta is not None:
            rec.config["inner_lr"] = beta
        return rec

    recs = [run("random", "none", 1, [0.0, -10.0, -20.0]),
            run("kshot", "reparam", 1, [0.0, 200.0, 400.0], [0.0, 100.0, 300.0], beta=now),
            run("kshot", "reparam", 2, [0.0, 400.0, 800.0], [0.0, 300.0, 500.0], beta=now),
            run("kshot", "reparam", 1, [0.0, 50.0, 100.0], [0.0, 60.0, 90.0], beta=0.1),
            run("kshot", "none", 1, [0.0, 20.0, 40.0], [0.0, 20.0, 40.0])]
    rows = budgets.readme_rows("cheetah_dir", recs)
    assert [r[1] for r in rows] == [f"K-shot (eq. 17), β = {now:g} ×2",
                                    "K-shot (eq. 17), β = 0.1 (off preset)",
                                    "context only", "random", "PEARL ×5",
                                    "MAML 343, ProMP 505, RL² 974 (finals at 320 M, 320 M, 40 M)"]
    # 100 k: 80 and 160 -> 120 ± 57; 500 k: 400 and 800; θ at 500 k: 300 and 500
    assert rows[0][2:] == ["120 ± 57", "360 ± 170", "600 ± 283", "400 ± 141"]
    assert rows[1][2:] == ["20", "60", "100", "90"]  # never pooled with the preset's β
    assert rows[2][-1] == rows[3][-1] == ""  # no step, so no θ column
    own = [budgets.pearl_logs_at("cheetah_dir", b) for b in budgets.BUDGETS]
    assert rows[4][2:] == [f"{v.mean():.0f} ± {v.std(ddof=1):.0f}" for v in own] + [""]
    assert [len(v) for v in own] == [5, 5, 5]
    assert rows[5][2:] == ["", "", "", ""]
    assert budgets.readme_rows("ant_dir", []) == []
    # the paper's claim: the method's seed mean at 500 k against MAML's 343 and ProMP's 505
    assert budgets.claim("cheetah_dir", recs) == (
        "cheetah_dir: K-shot 600 (n = 2), MAML 343, ProMP 505: above both (+257, +95) at "
        "1/641 of their env steps")
    low = [run("kshot", "reparam", 3, [0.0, 200.0, 400.0], beta=now)]
    assert "above MAML only (+57, −105)" in budgets.claim("cheetah_dir", low)
    assert "below both" in budgets.claim("cheetah_dir", [run("kshot", "reparam", 4,
                                                             [0.0, 1.0, 2.0], beta=now)])
    assert budgets.claim("cheetah_dir", recs[3:]) == (
        "cheetah_dir: no K-shot record reaches 500 k env steps")  # off-preset β: not counted


def test_the_readme_long_table_is_the_one_the_committed_records_give():
    root = Path(__file__).resolve().parents[1]
    table = budgets.readme_table(root / "records" / "long")
    assert table.count("\n") >= 4, "no long record found"
    assert table in (root / "README.md").read_text(), (
        "README's long-preset table differs from the records: paste the output of "
        "`python -m kshot_paper.budgets` into it")
