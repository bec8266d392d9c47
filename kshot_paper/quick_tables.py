"""The README's quick-preset tables, from the records: ``python -m kshot_paper.quick_tables``.

Final test-phase return per method, mean ± std over seeds (n in the table's caption, seeds of
one config counted once): nav2d's table, then one table with a column per MuJoCo benchmark
(Ant's column says the env steps its runs made, since its episodes end early). A score-function
row names its step size β, the value the docs show to matter for eq. (12). Then what the
MuJoCo trials and test episodes do (:func:`behaviour_table`). A test keeps the README's tables
equal to what this prints for ``records/quick``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from kshot_paper.records import METHOD_NAMES, Record, load_records, unique_configs
from kshot_paper.records import TABLE_ORDER as ORDER

MUJOCO = ("cheetah_dir", "cheetah_vel", "ant_dir")


def _label(key: tuple[str, str], recs: list[Record]) -> str:
    label = METHOD_NAMES[key][0]
    if key == ("kshot", "score"):
        betas = sorted({r.config["inner_lr"] for r in recs})
        label += ", β = " + ", ".join(f"{b:g}" for b in betas)
    return label


def _cell(recs: list[Record], digits: int) -> str:
    v = np.array([r.info["final_eval"]["test/return"] for r in recs], float)
    if len(v) == 0:
        return "—"
    text = f"{v.mean():.{digits}f}" + (f" ± {v.std(ddof=1):.{digits}f}" if len(v) > 1 else "")
    return text.replace("-", "−")


def _by_method(recs: list[Record]) -> dict[tuple[str, str], list[Record]]:
    groups: dict[tuple[str, str], list[Record]] = {}
    for rec in unique_configs(recs):
        key = (rec.config.get("method", "kshot"), rec.config.get("adaptation", "reparam"))
        if key in ORDER and rec.config.get("outer_estimator", "critic") == "critic":
            groups.setdefault(key, []).append(rec)
    return {key: groups[key] for key in ORDER if key in groups}


def _steps_range(recs: list[Record]) -> str:
    k = [r.info["env_steps"] / 1000 for r in recs]
    return f"{min(k):.0f}–{max(k):.0f} k steps"


def nav2d_table(records: list[Record]) -> str:
    groups = _by_method(records)
    lines = ["| nav2d | final test return |", "| --- | --- |"]
    lines += [f"| {_label(key, recs)} | {_cell(recs, 2)} |" for key, recs in groups.items()]
    return "\n".join(lines)


def mujoco_table(records: dict[str, list[Record]]) -> str:
    benches = [b for b in MUJOCO if records.get(b)]
    groups = {b: _by_method(records[b]) for b in benches}
    head = [f"{b} ({_steps_range(records[b])})" if b == "ant_dir" else b for b in benches]
    lines = ["| final test return | " + " | ".join(head) + " |",
             "| --- |" + " --- |" * len(benches)]
    keys = [key for key in ORDER if any(key in groups[b] for b in benches)]
    for key in keys:
        recs = [r for b in benches for r in groups[b].get(key, [])]
        cells = [_cell(groups[b].get(key, []), 1) for b in benches]
        lines.append(f"| {_label(key, recs)} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


#: per benchmark, the behaviour measure of the trials and of the test episode the README shows
#: (:func:`kshot_paper.behaviour.measures`): the sign fractions of the direction tasks, and on
#: cheetah_vel the trials' correlation with v* and the test's mean |v − v*|
README_MEASURES = {"cheetah_dir": ("trial_sign", "test_sign"),
                   "cheetah_vel": ("trial_corr", "test_error"),
                   "ant_dir": ("trial_sign", "test_sign")}
#: the methods whose behaviour the README shows: the method and its baseline (the docs show
#: every method's)
BEHAVIOUR_METHODS = (("kshot", "reparam"), ("kshot", "none"))


def behaviour_table(records: dict[str, list[Record]]) -> str:
    """What the K trials and the test episode do at the final evaluation, per MuJoCo benchmark
    (a column each) and method (a row for its trials, one for its test): the mean over seeds of
    :data:`README_MEASURES` with its 95 % t interval over seeds (cut to the measure's range),
    n in the row's label, or in the cell where the benchmarks' n differ. A benchmark whose
    records keep no behaviour shows "—"; no table without any."""
    from kshot_paper import behaviour

    benches = [b for b in MUJOCO if records.get(b)]
    tables = {b: behaviour.measures_table(records[b], b) for b in benches}
    tables = {b: t.set_index("method") for b, t in tables.items() if len(t)}
    if not tables:
        return ""
    lines = ["| mean over seeds [95 % t interval] | " + " | ".join(benches) + " |",
             "| --- |" + " --- |" * len(benches)]
    for episodes, which in (("trials", 0), ("test", 1)):
        for key in BEHAVIOUR_METHODS:
            label = METHOD_NAMES[key][0]
            ns = {int(t.loc[label, "n"]) for t in tables.values() if label in t.index}
            if not ns:
                continue
            cells = []
            for b in benches:
                if b not in tables or label not in tables[b].index:
                    cells.append("—")
                    continue
                row, name = tables[b].loc[label], README_MEASURES[b][which]
                low, high = row[f"{name}_low"], row[f"{name}_high"]
                cell = f"{row[name]:.2f}" + ("" if np.isnan(low) else f" [{low:.2f}, {high:.2f}]")
                if len(ns) > 1:
                    cell += f" (n = {int(row['n'])})"
                cells.append(cell.replace("-", "−"))
            head = label.split(" (")[0] + (f" (n = {ns.pop()})" if len(ns) == 1 else "")
            lines.append(f"| {head}, {episodes} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def readme_tables(root: str | Path = "records/quick") -> str:
    """nav2d's table, the MuJoCo table, then the MuJoCo behaviour table, a blank line between
    (each left out without records)."""
    root = Path(root)

    def recs(bench: str) -> list[Record]:
        folder = root / bench
        return load_records(folder) if folder.is_dir() else []

    parts = []
    nav = recs("nav2d")
    if nav:
        parts.append(nav2d_table(nav))
    mujoco = {b: recs(b) for b in MUJOCO}
    if any(mujoco.values()):
        parts.append(mujoco_table(mujoco))
        said = behaviour_table(mujoco)
        if said:
            parts.append(said)
    return "\n\n".join(parts)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m kshot_paper.quick_tables",
                                 description=__doc__.split("\n\n")[0])
    ap.add_argument("root", nargs="?", default="records/quick", type=Path,
                    help="one folder per benchmark (default records/quick)")
    args = ap.parse_args(argv)
    if not args.root.is_dir():
        ap.error(f"{args.root} is not a folder")
    text = readme_tables(args.root)
    if not text:
        ap.error(f"no COMPLETED record under {args.root}/<benchmark>")
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
