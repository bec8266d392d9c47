"""The README's quick-preset tables are what the records give."""

from pathlib import Path

import pandas as pd
import pytest

from kshot_paper import quick_tables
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
