"""Notebook outputs are anchored to the repository; a smoke run never writes outside ``runs/``."""

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from kshot_paper import outputs, reproduce

ROOT = outputs.ROOT
#: what a run may change: its own outputs, environments and caches
SKIP = {".git", ".venv", ".venv-lock", "runs", "__pycache__", ".pytest_cache", ".ruff_cache",
        ".ipynb_checkpoints"}


def tree_state(root: Path) -> dict[str, tuple[int, int]]:
    """(size, mtime) of every file under ``root`` outside :data:`SKIP`."""
    state = {}
    for dirpath, dirnames, filenames in os.walk(root):
        dirnames[:] = [d for d in dirnames if d not in SKIP and not d.endswith(".egg-info")]
        for name in filenames:
            p = Path(dirpath) / name
            st = p.stat()
            state[str(p.relative_to(root))] = (st.st_size, st.st_mtime_ns)
    return state


def test_the_root_is_the_repository_whatever_the_working_directory(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert (outputs.ROOT / "kshot_paper" / "outputs.py").is_file()
    assert outputs.resolve("runs/x") == ROOT / "runs" / "x"
    assert outputs.resolve(tmp_path / "y") == tmp_path / "y"


@pytest.mark.parametrize("preset", ["smoke", "quick"])
def test_preset_defaults(preset):
    fig, rec = outputs.outputs(preset, "nav2d")
    assert rec == ROOT / "runs" / preset / "records" / "nav2d"
    assert fig == ROOT / "runs" / preset / "figures"  # never the committed figures/ by default


@pytest.mark.parametrize("path", ["figures", "figures/sub", "records/quick/nav2d",
                                  "notebooks/../figures"])
def test_smoke_is_refused_the_committed_folders(path):
    with pytest.raises(ValueError, match="smoke"):
        outputs.writable("smoke", path)
    with pytest.raises(ValueError, match="smoke"):
        outputs.outputs("smoke", "nav2d", figures=path)
    assert outputs.writable("quick", path) == (ROOT / path).resolve()


def test_smoke_may_write_elsewhere(tmp_path):
    assert outputs.writable("smoke", "runs/smoke/figures") == ROOT / "runs/smoke/figures"
    assert outputs.writable("smoke", tmp_path) == tmp_path
    assert outputs.writable("smoke", "figures_old") == ROOT / "figures_old"  # a prefix only


def test_reproduce_refuses_a_smoke_batch_into_figures_before_any_work(tmp_path, capsys):
    before = tree_state(ROOT / "figures")
    with pytest.raises(SystemExit):
        reproduce.main(["--preset", "smoke", "--out", str(tmp_path),
                        "--figures", str(ROOT / "figures")])
    assert "figures/" in capsys.readouterr().err
    assert not any(tmp_path.iterdir())
    assert tree_state(ROOT / "figures") == before


@pytest.mark.parametrize("cwd", ["tmp", "notebooks"], ids=lambda c: f"bias_analysis-from-{c}")
def test_papermill_cli_from_another_folder_changes_nothing_outside_runs(cwd, tmp_path,
                                                                        pytestconfig):
    """``papermill notebooks/bias_analysis.ipynb out.ipynb -p preset smoke``, run from a
    foreign folder and from ``notebooks/`` (JupyterLab's working directory)."""
    workdir = tmp_path / "elsewhere" if cwd == "tmp" else ROOT / "notebooks"
    workdir.mkdir(exist_ok=True)
    dst = tmp_path / "executed.ipynb"
    figure = ROOT / "runs" / "smoke" / "figures" / "bias_analysis.png"
    before = tree_state(ROOT)
    t0 = time.time_ns()
    capman = pytestconfig.pluginmanager.getplugin("capturemanager")
    with capman.global_and_fixture_disabled():
        print(f"\n  papermill bias_analysis.ipynb -p preset smoke, working directory {cwd}/",
              flush=True)
    subprocess.run([sys.executable, "-m", "papermill", str(ROOT / "notebooks" /
                    "bias_analysis.ipynb"), str(dst), "-p", "preset", "smoke",
                    "-k", reproduce.KERNEL, "--no-progress-bar"],
                   cwd=workdir, check=True, capture_output=True, timeout=600)
    assert tree_state(ROOT) == before
    assert figure.stat().st_mtime_ns >= t0  # the smoke figure went to runs/smoke/figures
    assert (ROOT / "runs" / "smoke" / "bias_summary.json").stat().st_mtime_ns >= t0
    if cwd == "tmp":
        assert list(workdir.iterdir()) == []


def test_reproduce_draws_into_runs_unless_told_to_replace_the_committed_figures(monkeypatch):
    planned = []
    monkeypatch.setattr(reproduce, "run_jobs", lambda jobs, out: planned.append(jobs) or [])
    monkeypatch.chdir(ROOT)
    reproduce.main(["--preset", "quick"])  # what `make reproduce` runs
    assert {j.parameters["figures_dir"] for j in planned[-1]} == {
        str(ROOT / "runs" / "quick" / "figures")}
    # `make figures`: the committed figures from the committed records, and nothing trained
    reproduce.main(["--only", "figures", "--records", "records/quick", "--figures", "figures"])
    (job,) = planned[-1]
    assert job.parameters["figures_dir"] == str(ROOT / "figures")
    assert job.parameters["records_dir"] == str(ROOT / "records" / "quick")
    make = (ROOT / "Makefile").read_text()
    assert "--records records/quick --figures figures" in make
