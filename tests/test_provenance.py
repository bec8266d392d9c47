"""Every committed record names the code that trained it: a commit on main, from a clean tree.

Two groups are older than that rule and are listed here by name, so a new record cannot join
them unnoticed: the first quick records and two nav2d probes were trained before records named
their commit (each was rerun from main); six long records name commits that never reached main
and are kept under ``records/not_on_main/`` (each was rerun from main into ``records/long/``).
"""

import json
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
RECORDS = ROOT / "records"

#: trained before ``run.info["code"]`` existed
NO_COMMIT = {*(f"no_commit/quick/{b}" for b in ("nav2d", "cheetah_dir", "cheetah_vel", "ant_dir")),
             *(f"no_commit/probes/nav2d/{p}" for p in ("twin_check_s3", "twin_fh_clock_s1"))}
#: trained at commits that are not on main (their code cannot be checked out): kept under
#: ``not_on_main/``, out of every table and figure of the README
NOT_ON_MAIN = {*(f"not_on_main/long/{b}/{run}" for b in ("cheetah_dir", "cheetah_vel")
                 for run in ("random_seed1", "random_seed2", "kshot_seed1_inner_lr-0.1"))}


def test_records_kept_under_not_on_main_are_only_those_listed_and_none_is_elsewhere():
    kept = {_name(p) for p in _records() if _name(p).startswith("not_on_main/")}
    assert kept <= NOT_ON_MAIN
    assert all(name.startswith("not_on_main/") for name in NOT_ON_MAIN)


def _records() -> list[Path]:
    return sorted(p.parent for p in RECORDS.rglob("run.json"))


def _name(run_dir: Path) -> str:
    return str(run_dir.relative_to(RECORDS))


def _listed_without_commit(name: str) -> bool:
    return any(name == g or name.startswith(g + "/") for g in NO_COMMIT)


def _git(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(["git", "-C", str(ROOT), *args], capture_output=True, text=True)


def test_every_record_names_a_commit_and_a_clean_tree_or_is_listed():
    assert len(_records()) > 100
    unlisted = []
    for run_dir in _records():
        code = json.loads((run_dir / "info.json").read_text()).get("code") or {}
        name = _name(run_dir)
        if not code.get("commit"):
            if not _listed_without_commit(name):
                unlisted.append(f"{name}: names no commit")
        elif code.get("uncommitted_changes") is not False:
            unlisted.append(f"{name}: trained from a tree with uncommitted changes")
        elif _listed_without_commit(name):
            unlisted.append(f"{name}: names a commit, so drop it from NO_COMMIT")
    assert not unlisted, "\n".join(unlisted)


def test_every_named_commit_is_on_main_or_is_listed():
    if _git("rev-parse", "--is-shallow-repository").stdout.strip() != "false":
        pytest.skip("a shallow clone holds no history to find the records' commits in")
    wrong = []
    for run_dir in _records():
        commit = (json.loads((run_dir / "info.json").read_text()).get("code") or {}).get("commit")
        if not commit:
            continue
        on_main = _git("merge-base", "--is-ancestor", commit, "HEAD").returncode == 0
        name = _name(run_dir)
        if on_main == (name in NOT_ON_MAIN):
            wrong.append(f"{name}: commit {commit[:10]} is " + (
                "on main, so drop it from NOT_ON_MAIN" if on_main else "not on main"))
    assert not wrong, "\n".join(wrong)
    assert NOT_ON_MAIN <= {_name(p) for p in _records()}  # no stale entry


def test_every_committed_record_with_checksums_matches_them():
    """A sealed record that no longer matches its ``SHA256SUMS`` would be skipped by every
    table (with a warning) and silently drop out of a figure: here it fails by name."""
    from kshot_paper.records import CHECKSUMS, verify_checksums

    sealed = [d for d in _records() if (d / CHECKSUMS).exists()]
    for run_dir in sealed:
        verify_checksums(run_dir)


REPRODUCED = sorted(p.parent.name for p in
                    (RECORDS / "probes" / "reproducibility").glob("*/kshot_seed1_to_100k"))


@pytest.mark.parametrize("benchmark", REPRODUCED)
def test_a_long_record_reruns_from_main_bit_for_bit(benchmark):
    """The probes reran the long preset's K-shot seed 1 from main up to 100 k env steps
    (``max_env_steps`` only ends a run): every value one logged at a step the committed record
    logged is the committed value, exactly."""
    probe = RECORDS / "probes" / "reproducibility" / benchmark / "kshot_seed1_to_100k"
    committed_dir = RECORDS / "long" / benchmark / "kshot_seed1"
    rerun = json.loads((probe / "metrics.json").read_text())
    first = json.loads((committed_dir / "metrics.json").read_text())
    config = json.loads((probe / "config.json").read_text())
    committed = json.loads((committed_dir / "config.json").read_text())
    same = [k for k in committed if k not in ("max_env_steps", "progress")]
    assert {k: config[k] for k in same} == {k: committed[k] for k in same}
    assert {k: config[k] for k in set(config) - set(committed)} == {  # added since: all off
        "batch_transitions": 0, "critic_dropout": 0.0, "critic_layer_norm": False,
        "encoder_every": 1}
    compared = 0
    for name, logged in rerun.items():
        at = dict(zip(first[name]["steps"], first[name]["values"], strict=True))
        for step, value in zip(logged["steps"], logged["values"], strict=True):
            if step in at:
                assert value == at[step], (name, step)
                compared += 1
    assert compared > 1000 and max(rerun["test/return"]["steps"]) >= 100_000


def test_the_reproducibility_probes_cover_the_cheetah():
    assert "cheetah_dir" in REPRODUCED
