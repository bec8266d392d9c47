"""Fault injection at the smoke preset: a signal in the middle of a checkpoint write, a NaN at a
chosen update, a full disk. Each run ends FAILED or INTERRUPTED, the checkpoint before the fault
stays on disk, finite, and resuming from it gives the metrics of a run that had no fault."""

import errno
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from sacred.observers import FileStorageObserver

from kshot_paper import checkpoint
from kshot_paper.checkpoint import CheckpointError, non_finite_entries, save_checkpoint
from kshot_paper.train import ex
from kshot_paper.trainer import KShotTrainer, NonFiniteError

ARGS = {"seed": 5, "n_iterations": 4, "checkpoint_every": 1, "eval_every": 2, "progress": False}
FAULT_AT_SAVE = 3  # the checkpoint of iteration 3: the one of iteration 2 is on disk


def observed(runs: Path, **updates):
    """An in-process nav2d smoke run recorded into ``runs``: (its run directory, its error)."""
    obs = FileStorageObserver(str(runs))
    ex.observers.append(obs)
    error = None
    try:
        ex.run(named_configs=["nav2d", "smoke"], config_updates={**ARGS, **updates},
               options={"--loglevel": "ERROR"})
    except (Exception, KeyboardInterrupt) as err:  # noqa: BLE001 (the test inspects it)
        error = err
    finally:
        ex.observers.remove(obs)
    return Path(obs.dir), error


def metrics(run_dir: Path) -> dict:
    m = json.loads((run_dir / "metrics.json").read_text())
    return {k: (v["steps"], v["values"]) for k, v in m.items()}


def status(run_dir: Path) -> str:
    return json.loads((run_dir / "run.json").read_text())["status"]


def saved_iteration(run_dir: Path) -> int:
    state = torch.load(run_dir / checkpoint.CHECKPOINT_NAME, weights_only=False)
    assert non_finite_entries(state) == []
    return state["trainer"]["iteration"]


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The metrics of the same run without any fault."""
    run_dir, error = observed(tmp_path_factory.mktemp("reference"))
    assert error is None and status(run_dir) == "COMPLETED"
    return metrics(run_dir)


def assert_resumes_to(reference, run_dir: Path, tmp_path: Path) -> None:
    resumed, error = observed(tmp_path / "resumed", resume=str(run_dir))
    assert error is None and status(resumed) == "COMPLETED"
    assert metrics(resumed) == reference
    assert not list(run_dir.glob(checkpoint.TEMP_PATTERN))  # the stale temp file is gone


def ignore_sigint():
    signal.signal(signal.SIGINT, signal.SIG_IGN)


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM, signal.SIGINT],
                         ids=["SIGKILL", "SIGTERM", "SIGINT"])
def test_a_signal_during_a_checkpoint_write_keeps_the_previous_checkpoint(sig, reference,
                                                                          tmp_path):
    """The command-line run pauses inside its third checkpoint write (the test-only hook) and
    gets the signal there: SIGTERM and SIGINT end it INTERRUPTED without a temp file, SIGKILL
    leaves one; in each case the checkpoint of iteration 2 is intact and resumes. SIGINT is
    sent to a run started with SIGINT ignored, as a shell starts a background job."""
    marker = tmp_path / "paused"
    env = {**os.environ, checkpoint.PAUSE_ENV: f"{FAULT_AT_SAVE}:{marker}"}
    args = [f"{k}={v}" for k, v in ARGS.items()]
    log = tmp_path / "stderr.txt"
    with log.open("w") as err:
        proc = subprocess.Popen([sys.executable, "-m", "kshot_paper.train", "-l", "ERROR", "-F",
                                 str(tmp_path / "runs"), "with", "nav2d", "smoke", *args],
                                cwd=tmp_path, env=env, stdout=subprocess.DEVNULL, stderr=err,
                                preexec_fn=ignore_sigint if sig == signal.SIGINT else None)
    try:
        deadline = time.time() + 120
        while not marker.exists() and proc.poll() is None and time.time() < deadline:
            time.sleep(0.05)
        assert marker.exists(), log.read_text()[-2000:]
        run_dir = tmp_path / "runs" / "1"
        assert len(list(run_dir.glob(checkpoint.TEMP_PATTERN))) == 1  # the write in progress
        proc.send_signal(sig)
        rc = proc.wait(timeout=60)
    finally:
        proc.kill()
        proc.wait()
    assert saved_iteration(run_dir) == FAULT_AT_SAVE - 1
    temps = list(run_dir.glob(checkpoint.TEMP_PATTERN))
    if sig == signal.SIGKILL:
        assert rc == -signal.SIGKILL and len(temps) == 1
    else:
        assert rc == 128 + sig and temps == []
        assert status(run_dir) == "INTERRUPTED"
    assert_resumes_to(reference, run_dir, tmp_path)


def test_nan_at_a_chosen_update_fails_naming_it_and_keeps_the_last_finite_checkpoint(
        reference, tmp_path, monkeypatch):
    """A NaN gradient in the second critic update of iteration 3: the error names the first
    parameter it reached, the update and the iteration; the checkpoint of iteration 2 stays."""
    original = KShotTrainer._clip
    target = "iteration 3, critic update 2 of 2"
    poisoned = []

    def clip_then_poison(self, params):
        params = list(params)
        original(self, params)
        if self.stage == target and not poisoned:
            poisoned.append(True)
            params[0].grad.fill_(float("nan"))

    monkeypatch.setattr(KShotTrainer, "_clip", clip_then_poison)
    run_dir, error = observed(tmp_path / "runs")
    assert isinstance(error, NonFiniteError)
    assert str(error) == (f"non-finite parameter q_net.q1.body.0.weight after the critic update "
                          f"(eqs. 9-10) ({target})")
    assert status(run_dir) == "FAILED"
    assert saved_iteration(run_dir) == 2
    monkeypatch.undo()
    assert_resumes_to(reference, run_dir, tmp_path)


def test_a_full_disk_during_a_save_fails_and_keeps_the_previous_checkpoint(
        reference, tmp_path, monkeypatch):
    """The third checkpoint's write raises ENOSPC after writing part of it: the run FAILS, the
    temp file is removed, the checkpoint of iteration 2 stays and resumes."""
    real_save, calls = torch.save, []

    def save_on_a_full_disk(obj, f, *a, **k):
        calls.append(1)
        if len(calls) == FAULT_AT_SAVE:
            f.write(b"partial")
            raise OSError(errno.ENOSPC, "No space left on device")
        return real_save(obj, f, *a, **k)

    monkeypatch.setattr(torch, "save", save_on_a_full_disk)  # what checkpoint.py imports
    run_dir, error = observed(tmp_path / "runs")
    assert isinstance(error, OSError) and error.errno == errno.ENOSPC
    assert status(run_dir) == "FAILED"
    assert saved_iteration(run_dir) == FAULT_AT_SAVE - 1
    assert not list(run_dir.glob(checkpoint.TEMP_PATTERN))
    monkeypatch.undo()
    assert_resumes_to(reference, run_dir, tmp_path)


def test_an_overflowing_critic_step_is_named_where_it_happens_and_never_checkpointed(tmp_path):
    """critic_lr=1e308 makes iteration 1's only critic step overflow: the error names that step,
    not the next iteration's adaptation, and no checkpoint is written."""
    run_dir, error = observed(tmp_path / "runs", critic_lr=1e308, critic_updates=1,
                              replay_meta_updates=0)
    assert isinstance(error, NonFiniteError)
    assert "after the critic update (eqs. 9-10) (iteration 1, critic update 1 of 1)" in str(error)
    assert status(run_dir) == "FAILED"
    assert not (run_dir / checkpoint.CHECKPOINT_NAME).exists()


def test_a_state_with_a_non_finite_value_is_never_written(tmp_path):
    save_checkpoint(tmp_path, {"trainer": {"w": torch.ones(3)}, "config": {}})
    before = (tmp_path / checkpoint.CHECKPOINT_NAME).read_bytes()
    for bad in (torch.tensor([1.0, float("nan")]), torch.tensor([float("inf")])):
        with pytest.raises(CheckpointError, match="non-finite values .*trainer/opt/state/0"):
            save_checkpoint(tmp_path, {"trainer": {"w": torch.ones(3),
                                                   "opt": {"state": [bad]}}, "config": {}})
    assert (tmp_path / checkpoint.CHECKPOINT_NAME).read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == [checkpoint.CHECKPOINT_NAME]


def test_a_stale_temp_file_is_removed_at_the_next_save(tmp_path):
    stale = tmp_path / ".checkpoint-killed.tmp"
    stale.write_bytes(b"")
    save_checkpoint(tmp_path, {"trainer": {}, "config": {}})
    assert sorted(p.name for p in tmp_path.iterdir()) == [checkpoint.CHECKPOINT_NAME]


# -- one writer per checkpoint folder, checksummed checkpoints, a resume at the end ------------

def test_a_second_run_on_a_live_checkpoint_folder_is_refused_and_touches_nothing(tmp_path):
    """Run A (a command-line run) pauses inside a checkpoint write in folder ck; run B, given
    the same checkpoint_dir, fails before any work naming A, and A's temp file and checkpoint
    are as A left them (before the lock, B's first save deleted A's live temp file)."""
    ck, marker = tmp_path / "ck", tmp_path / "paused"
    env = {**os.environ, checkpoint.PAUSE_ENV: f"2:{marker}"}
    args = [f"{k}={v}" for k, v in {**ARGS, "checkpoint_dir": str(ck)}.items()]
    proc = subprocess.Popen([sys.executable, "-m", "kshot_paper.train", "-l", "ERROR", "-F",
                             str(tmp_path / "a"), "with", "nav2d", "smoke", *args],
                            cwd=tmp_path, env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    try:
        deadline = time.time() + 120
        while not marker.exists() and proc.poll() is None and time.time() < deadline:
            time.sleep(0.05)
        assert marker.exists()
        live = sorted(ck.glob(checkpoint.TEMP_PATTERN))
        before = (ck / checkpoint.CHECKPOINT_NAME).read_bytes()
        assert len(live) == 1
        run_dir, error = observed(tmp_path / "b", checkpoint_dir=str(ck), seed=6)
        assert isinstance(error, CheckpointError)
        assert f"checkpoint folder {ck} is in use by another run (pid {proc.pid}" in str(error)
        assert status(run_dir) == "FAILED"
        assert sorted(ck.glob(checkpoint.TEMP_PATTERN)) == live
        assert (ck / checkpoint.CHECKPOINT_NAME).read_bytes() == before
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=60) == 128 + signal.SIGTERM
    finally:
        proc.kill()
        proc.wait()
    # once A has ended, its folder is free again: B resumes from it
    resumed, error = observed(tmp_path / "c", resume=str(ck))
    assert error is None and status(resumed) == "COMPLETED"


def test_a_resume_while_its_source_run_still_writes_is_refused(tmp_path):
    source, _ = observed(tmp_path / "runs", n_iterations=1)
    with checkpoint.CheckpointLock(source):
        run_dir, error = observed(tmp_path / "resumed", resume=str(source), n_iterations=1)
    assert isinstance(error, CheckpointError) and "is in use by another run" in str(error)
    assert status(run_dir) == "FAILED"


def test_resuming_from_the_final_checkpoint_changes_nothing(tmp_path):
    """The last checkpoint carries the final evaluation: a resume from it reports that
    evaluation instead of drawing a new one with a later random state."""
    run_dir, error = observed(tmp_path / "runs")
    assert error is None
    resumed, error = observed(tmp_path / "resumed", resume=str(run_dir))
    assert error is None and status(resumed) == "COMPLETED"
    info = [json.loads((d / "info.json").read_text()) for d in (run_dir, resumed)]
    assert info[1]["final_eval"] == info[0]["final_eval"]
    trajectories = [(d / "eval_trajectories.json").read_text() for d in (run_dir, resumed)]
    assert trajectories[1] == trajectories[0]
    assert metrics(resumed) == metrics(run_dir)


@pytest.mark.parametrize("seed", range(6))
def test_a_checkpoint_with_overwritten_bytes_is_refused_by_name(tmp_path, seed):
    """50 random bytes overwritten anywhere (the checksum included): refused, never loaded
    (before the checksum, 3 of 6 such files loaded silently)."""
    import numpy as np

    save_checkpoint(tmp_path, {"trainer": {"w": torch.arange(20_000.0)}, "config": {"a": 1}})
    path = tmp_path / checkpoint.CHECKPOINT_NAME
    data = bytearray(path.read_bytes())
    rng = np.random.default_rng(seed)
    at = len(data) - 60 if seed == 5 else int(rng.integers(0, len(data) - 50))
    data[at:at + 50] = rng.integers(0, 256, 50, dtype=np.uint8).tobytes()
    path.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match=f"checkpoint {path} is corrupt"):
        checkpoint.load_checkpoint(tmp_path)


def test_a_cut_short_checkpoint_is_refused_and_one_without_a_checksum_still_loads(tmp_path):
    save_checkpoint(tmp_path, {"trainer": {"w": torch.ones(3)}, "config": {}})
    path = tmp_path / checkpoint.CHECKPOINT_NAME
    path.write_bytes(path.read_bytes()[:-200])
    with pytest.raises(CheckpointError, match="no checksum at its end"):
        checkpoint.load_checkpoint(tmp_path)
    torch.save({"trainer": {"w": torch.ones(3)}, "config": {}}, path)  # the older format
    assert checkpoint.load_checkpoint(tmp_path)["trainer"]["w"].tolist() == [1.0, 1.0, 1.0]


def test_a_signal_while_sacred_sets_up_or_finishes_is_held_back(tmp_path):
    """Outside training SIGTERM does not kill the command (which would leave a RUNNING
    record): it is held, and stops the run at the start of training, before any work."""
    from kshot_paper import train

    before = signal.getsignal(signal.SIGTERM)
    with train.deferring_signals() as held:
        os.kill(os.getpid(), signal.SIGTERM)
        assert held == [signal.SIGTERM]
        with pytest.raises(train.Terminated, match="SIGTERM"):
            with train.interrupted_by_signals():
                raise AssertionError("training must not start")
        assert held == []
        os.kill(os.getpid(), signal.SIGINT)
        assert held == [signal.SIGINT]
    assert signal.getsignal(signal.SIGTERM) == before  # restored as it was
    assert train._deferred == []  # nothing held over to stop the next run


def test_an_adaptation_step_that_makes_the_policy_overflow_is_named_as_such(tmp_path):
    """inner_lr=1e30 leaves θ' finite but π's output NaN: the run fails naming the test
    episode of θ' and the step size (before: the environment's "the action must be finite")."""
    run_dir, error = observed(tmp_path / "runs", inner_lr=1e30)
    assert isinstance(error, NonFiniteError)
    assert "non-finite action of the policy" in str(error)
    assert "the test episode of θ′ (iteration 1)" in str(error) and "inner_lr=1e+30" in str(error)
    assert status(run_dir) == "FAILED"
