"""The README's quick-preset tables are what the records give."""

from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from scipy import stats

from kshot_paper import behaviour, quick_tables
from kshot_paper.records import Record

ROOT = Path(__file__).resolve().parents[1]


def rec(bench, method, adaptation, seed, ret, steps=96_000, beta=0.1):
    config = {"benchmark": bench, "method": method, "adaptation": adaptation, "seed": seed,
              "inner_lr": beta}
    return Record(Path(f"{bench}/{method}{adaptation}{seed}"), config,
                  {"final_eval": {"test/return": ret}, "env_steps": steps}, "COMPLETED",
                  pd.DataFrame(), None)


def test_each_cell_is_the_seed_mean_and_std_with_the_rows_in_the_readmes_order():
    nav = [rec("nav2d", "random", "none", 1, 0.5), rec("nav2d", "kshot", "score", 1, 2.0),
           rec("nav2d", "kshot", "reparam", 1, 2.0), rec("nav2d", "kshot", "reparam", 2, 3.0),
           rec("nav2d", "kshot", "reparam", 2, 3.0)]  # a seed's second record counts once
    with pytest.warns(UserWarning, match="counted once"):
        text = quick_tables.nav2d_table(nav)
    assert text.splitlines()[2:] == [  # std over seeds 1, 2 (ddof 1); one seed: no std
        "| K-shot (reparam, eq. 17) | 2.50 ± 0.71 |",
        "| score function (eq. 12), β = 0.1 | 2.00 |",
        "| random | 0.50 |"]
    mujoco = {"cheetah_dir": [rec("cheetah_dir", "kshot", "none", 1, -12.25)],
              "ant_dir": [rec("ant_dir", "kshot", "reparam", 1, 100.0, steps=38_400),
                          rec("ant_dir", "oracle", "none", 1, 50.0, steps=55_600)]}
    lines = quick_tables.mujoco_table(mujoco).splitlines()
    assert lines[0] == "| final test return | cheetah_dir | ant_dir (38–56 k steps) |"
    assert lines[2:] == ["| K-shot (reparam, eq. 17) | — | 100.0 |",
                         "| context only (no adaptation) | −12.2 | — |",
                         "| oracle (true task) | — | 50.0 |"]


def behaving(bench, method, seed, tasks, velocities, adaptation="reparam"):
    """A record whose final evaluation's episodes ([task, episode] → one x-velocity for every
    step; the last episode is the test) move as given."""
    v = np.repeat(np.asarray(velocities, float)[..., None], 4, axis=2)
    r = rec(bench, method, adaptation, seed, 0.0)
    r.behaviour = {"96000": {"tasks": tasks, "x_velocity": behaviour.encode(v)}}
    return r


def test_the_behaviour_table_gives_each_benchmarks_measure_per_method_with_a_seed_t_interval():
    ways = [{"direction": 1}, {"direction": -1}]
    # seed 1: the trials and test go the task's way on both tasks; seed 2: only on task +1
    kshot = [behaving("cheetah_dir", "kshot", 1, ways, [[1, 1, 1], [-1, -1, -1]]),
             behaving("cheetah_dir", "kshot", 2, ways, [[1, 1, 1], [1, 1, 1]])]
    speeds = [{"velocity": v} for v in (0.5, 1.0, 2.0)]
    vel = [behaving("cheetah_vel", "kshot", s, speeds, [[v * s, v, v + 0.5] for v in (0.5, 1, 2)])
           for s in (1, 2, 3)]  # trials follow v* (correlation 1); tests miss by 0.5 a step
    slower = [[1.5, 1.5, 2], [1, 1, 1], [0.5, 0.5, 2]]  # trials slow down as v* grows
    vel.append(behaving("cheetah_vel", "kshot", 1, speeds, slower, adaptation="none"))
    vel.append(behaving("cheetah_vel", "oracle", 1, speeds, slower, adaptation="none"))
    corr = f"{np.corrcoef([1.5, 1, 0.5], [0.5, 1, 2])[0, 1]:.2f}".replace("-", "−")
    silent = [rec("ant_dir", "kshot", "reparam", 1, 9)]  # keeps no behaviour.json
    lines = quick_tables.behaviour_table({"cheetah_dir": kshot, "cheetah_vel": vel,
                                          "ant_dir": silent}).splitlines()
    assert lines[0] == ("| mean over seeds [95 % t interval] | cheetah_dir | cheetah_vel "
                        "| ant_dir |")
    half = stats.t.ppf(0.975, 1) * np.std([1.0, 0.5], ddof=1) / np.sqrt(2)
    assert 0.75 - half < 0 and 0.75 + half > 1  # so a fraction's interval is cut to [0, 1]
    # n differs between the benchmarks (2, 3): in the cells; ant's records keep no behaviour
    assert lines[2] == ("| K-shot, trials | 0.75 [0.00, 1.00] (n = 2) | 1.00 [1.00, 1.00] (n = 3) "
                        "| — |")
    # context only's one seed: no interval; the oracle's row is left to the docs
    assert lines[3] == f"| context only (n = 1), trials | — | {corr} | — |"
    assert lines[4] == ("| K-shot, test | 0.75 [0.00, 1.00] (n = 2) | 0.50 [0.50, 0.50] (n = 3) "
                        "| — |")
    assert lines[5] == "| context only (n = 1), test | — | 0.50 | — |"
    assert len(lines) == 6
    assert quick_tables.behaviour_table({"ant_dir": silent}) == ""


def test_the_readmes_quick_tables_are_the_ones_the_committed_records_give():
    text = quick_tables.readme_tables(ROOT / "records" / "quick")
    readme = (ROOT / "README.md").read_text()
    for table in text.split("\n\n"):
        assert table in readme, ("a quick-preset table of the README differs from the records: "
                                 "paste the output of `python -m kshot_paper.quick_tables`\n"
                                 + table)
    assert text.count("\n| ") >= 10  # both tables, every method


def test_the_command_says_when_a_folder_holds_no_records(tmp_path, capsys):
    for folder, said in ((tmp_path, "no COMPLETED record"), (tmp_path / "x", "is not a folder")):
        with pytest.raises(SystemExit) as exit_:
            quick_tables.main([str(folder)])
        assert exit_.value.code == 2 and said in capsys.readouterr().err
