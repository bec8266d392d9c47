"""The command lines' rough edges: no import warning, refused observers, the LICENSE."""

import importlib.util
import os
import subprocess
import sys
from pathlib import Path

import pytest

from kshot_paper import train

ROOT = Path(__file__).resolve().parents[1]


def test_importing_the_experiment_prints_no_pkg_resources_warning():
    env = {**os.environ, "PYTHONWARNINGS": "default"}  # show every warning once
    out = subprocess.run([sys.executable, "-c", "import kshot_paper.train"], env=env,
                         capture_output=True, text=True, check=True, cwd=ROOT)
    assert "pkg_resources" not in out.stderr
    assert out.stderr == ""


@pytest.mark.skipif(importlib.util.find_spec("pymongo") is not None,
                    reason="pymongo installed: -m works")
@pytest.mark.parametrize("flag", ["-m", "--mongo_db"])
def test_mongo_observer_is_refused_with_a_message_before_any_work(flag, capsys, tmp_path,
                                                                  monkeypatch):
    monkeypatch.chdir(tmp_path)
    observers = list(train.ex.observers)
    with pytest.raises(SystemExit) as exc:
        train.cli(["kshot_paper.train", flag, "localhost:27017", "with", "nav2d", "smoke"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert flag in err and "pymongo" in err and "-F DIR" in err
    assert train.ex.observers == observers and not any(tmp_path.iterdir())


def test_a_config_value_after_with_is_not_taken_for_a_flag():
    assert train._unavailable_observer(["t", "with", "nav2d", "smoke"]) is None
    assert train._unavailable_observer(["t", "-F", "x", "with", "-m"]) is None


def test_license_is_the_mit_license_pyproject_declares():
    text = (ROOT / "LICENSE").read_text()
    assert text.startswith("MIT License") and "the kshot-paper authors" in text
    assert 'license = { text = "MIT" }' in (ROOT / "pyproject.toml").read_text()


def test_a_run_record_says_where_it_trained(tmp_path):
    import platform

    import torch
    from sacred.observers import FileStorageObserver

    from kshot_paper import records
    from kshot_paper.train import ex

    obs = FileStorageObserver(str(tmp_path / "runs"))
    ex.observers.append(obs)
    try:
        ex.run(named_configs=["nav2d", "smoke"], config_updates={"progress": False,
                                                                 "n_iterations": 1},
               options={"--loglevel": "ERROR"})
    finally:
        ex.observers.remove(obs)
    machine = records.load_record(obs.dir).info["machine"]
    assert machine["device"] == "cpu" and machine["torch"] == torch.__version__
    assert machine["python"] == platform.python_version() and machine["cpu"]


def test_sacreds_sql_observer_records_a_run_in_sqlite(tmp_path):
    """``-s sqlite:///runs.db`` (SQLAlchemy is in the lock) records the run, its config and its
    result; with ``-F DIR`` beside it the files (metrics, checkpoints) are kept as well."""
    import json
    import sqlite3

    cmd = [sys.executable, "-m", "kshot_paper.train", "-l", "ERROR", "-s", "sqlite:///runs.db",
           "-F", "files", "with", "nav2d", "smoke", "seed=7", "progress=False"]
    subprocess.run(cmd, check=True, cwd=tmp_path, capture_output=True, text=True, timeout=300)
    with sqlite3.connect(tmp_path / "runs.db") as db:
        (status, config, result), = db.execute("select status, config, result from run")
    assert status == "COMPLETED" and json.loads(config)["seed"] == 7
    (run_dir,) = [p for p in (tmp_path / "files").iterdir() if p.name != "_sources"]
    files = json.loads((run_dir / "info.json").read_text())  # the id the database gave
    assert result == pytest.approx(files["final_eval"]["test/return"])
    assert not (tmp_path / "runs").exists()  # an observer was named: no default runs/
