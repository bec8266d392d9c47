"""Sweeps on Ray: a cluster on 127.0.0.1 that the tests start and stop, joined by address.

The sweeps run as the command line does (``python -m kshot_paper.experiments``), in their own
process: the retry after a worker is killed, the second sweep that runs nothing, and Ctrl-C
are all seen from outside, as a user sees them.
"""

import contextlib
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

from kshot_paper import experiments
from kshot_paper.records import load_records

#: every smoke run here: 8 nav2d iterations, a checkpoint after each (time to kill one mid-run)
SET = ["--set", "n_iterations=8"]
UPDATES = (("n_iterations", 8),)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _processes_under(marker: str) -> list[int]:
    """Processes whose command line names ``marker`` (this cluster's temp folder: its GCS,
    raylet and helpers), and all their descendants (the workers, renamed ``ray::...``)."""
    parent, roots = {}, []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            parent[int(d.name)] = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
            if marker in (d / "cmdline").read_bytes().decode(errors="replace"):
                roots.append(int(d.name))
        except (OSError, IndexError, ValueError):
            continue
    found, frontier = set(roots), list(roots)
    while frontier:
        pid = frontier.pop()
        kids = [p for p, pp in parent.items() if pp == pid and p not in found]
        found.update(kids)
        frontier += kids
    return sorted(found)


def _alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


@pytest.fixture(scope="module")
def cluster():
    """A one-node Ray cluster on 127.0.0.1 (2 CPUs) in a temp folder of its own, run by a
    blocking ``ray start`` that stops exactly its own processes when terminated (``ray stop``
    would stop every Ray on the machine); what might survive it is killed by its folder."""
    temp = tempfile.mkdtemp(prefix="rk")  # short: Ray's socket paths are limited
    env = {**os.environ, "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0"}  # Ray on the loopback only
    address = f"127.0.0.1:{_free_port()}"
    head = subprocess.Popen(
        [str(Path(sys.executable).with_name("ray")), "start", "--head", "--block",
         "--node-ip-address=127.0.0.1", f"--port={address.split(':')[1]}", "--num-cpus=2",
         "--include-dashboard=false", "--disable-usage-stats", f"--temp-dir={temp}"],
        env=env, stdout=open(Path(temp, "head.log"), "w"), stderr=subprocess.STDOUT)
    try:
        log = Path(temp, "head.log")
        _wait_for(lambda: "Ray runtime started" in log.read_text() or head.poll() is not None,
                  timeout=240, what="the Ray head")
        assert head.poll() is None, log.read_text()
        yield address, env
    finally:
        head.terminate()
        try:
            head.wait(timeout=60)
        except subprocess.TimeoutExpired:
            head.kill()
        for pid in _processes_under(temp):
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
        shutil.rmtree(temp, ignore_errors=True)


def _sweep(cluster, store, *words, **popen):
    address, env = cluster
    cmd = [sys.executable, "-m", "kshot_paper.experiments", "--benchmark", "nav2d",
           "--preset", "smoke", "--store", str(store), "--address", address, *SET, *words]
    return subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, **popen)


def _finish(proc, timeout=420):
    out, _ = proc.communicate(timeout=timeout)
    return proc.returncode, out


def _wait_for(predicate, timeout=300, what="condition"):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


def _holder(store):
    """The lock file of the store's one run, once its training subprocess has started."""
    for lock in Path(store, "locks").glob("*.lock"):
        try:
            holder = json.loads(lock.read_text() or "{}")
        except ValueError:  # being rewritten
            continue
        if "run_pid" in holder and list(Path(store).glob("*/checkpoint.pt")):
            return holder
    return None


@pytest.fixture(scope="module")
def smoke_sweep(cluster, tmp_path_factory):
    store = tmp_path_factory.mktemp("sweep") / "runs"
    code, out = _finish(_sweep(cluster, store, "kshot=2", "random=1"))
    return store, code, out


def test_a_smoke_sweep_runs_every_run_on_the_cluster_and_reports_each(cluster, smoke_sweep):
    store, code, out = smoke_sweep
    assert code == 0, out
    assert f"Ray at {cluster[0]}: 2 CPUs" in out  # joined the test's cluster, not a new one
    recs = load_records(store, benchmark="nav2d")
    assert sorted((r.config["method"], r.config["seed"]) for r in recs) == \
        [("kshot", 1), ("kshot", 2), ("random", 1)]
    assert all(r.config["n_iterations"] == 8 for r in recs)
    for rec in recs:  # one result line per finished run, with the record's own numbers
        name = f"{rec.config['method']}_seed{rec.config['seed']}_n_iterations-8"
        ret = rec.info["final_eval"]["test/return"]
        assert f"{name}: test return {ret:.2f} after {rec.info['env_steps']} env steps" in out
    assert "training 3 runs, 2 at a time" in out
    counted = sorted(line.split("]")[0] + "]" for line in out.splitlines()
                     if line.startswith("[") and "/3] " in line)
    assert counted == ["[1/3]", "[2/3]", "[3/3]"]  # n of N, each run once
    assert out.strip().splitlines()[-1] == "3 runs: 3 completed, 0 failed, 0 skipped"


def test_a_second_sweep_over_the_same_store_runs_nothing(cluster, smoke_sweep):
    store, code, _ = smoke_sweep
    assert code == 0
    before = sorted(p.name for p in store.iterdir())
    code, out = _finish(_sweep(cluster, store, "kshot=2", "random=1"))
    assert code == 0, out
    assert out.strip().splitlines()[-1] == "3 runs: 0 completed, 0 failed, 3 skipped"
    assert ("skipped 3 of 3 runs, COMPLETED before: kshot_seed1_n_iterations-8, "
            "kshot_seed2_n_iterations-8, random_seed1_n_iterations-8") in out
    assert "Ray at" not in out  # nothing to run: Ray was not even joined
    assert sorted(p.name for p in store.iterdir()) == before


def test_a_killed_worker_is_retried_and_the_record_equals_an_uninterrupted_run(
        cluster, smoke_sweep, tmp_path):
    reference = experiments.existing(experiments.RunSpec("nav2d", "smoke", "kshot", 1, UPDATES),
                                     smoke_sweep[0])
    store = tmp_path / "runs"
    proc = _sweep(cluster, store, "kshot=1", "--retries", "1")
    holder = _wait_for(lambda: _holder(store), what="a checkpoint of the run")
    os.kill(holder["pid"], signal.SIGKILL)  # the Ray worker that runs the task
    code, out = _finish(proc)
    assert code == 0, out
    assert "kshot_seed1_n_iterations-8: attempt 1 failed" in out
    assert not _alive(holder["run_pid"])  # its training subprocess died with it
    recs = load_records(store, status=None)
    killed = [r for r in recs if r.status != "COMPLETED"]
    done = [r for r in recs if r.status == "COMPLETED"]
    assert len(killed) == 1 and len(done) == 1
    assert len(killed[0].metric("loss/q")) < len(done[0].metric("loss/q"))  # killed mid-run
    assert done[0].info["resumed_from"]["path"] == str(killed[0].path)
    assert f"resumed from run {killed[0].path.name}" in out
    def ordered(frame):
        return frame.sort_values(["name", "step"], kind="stable", ignore_index=True)

    assert ordered(done[0].metrics).equals(ordered(reference.metrics))
    assert done[0].info["final_eval"] == reference.info["final_eval"]


def test_a_failing_run_is_retried_then_counted_failed_with_its_error(cluster, tmp_path):
    store = tmp_path / "runs"
    code, out = _finish(_sweep(cluster, store, "kshot=1", "--set", "gamma=2", "--retries", "1"))
    assert code == 1, out
    assert "kshot_seed1_gamma-2_n_iterations-8: attempt 1 failed (RunFailed: exit 1;" in out
    assert "FAILED after 2 attempts" in out and "gamma=2 is not allowed" in out
    assert out.strip().splitlines()[-1] == "1 runs: 0 completed, 1 failed, 0 skipped"
    assert [r.status for r in load_records(store, status=None)] == ["FAILED", "FAILED"]


def test_ctrl_c_stops_a_background_sweep_and_leaves_the_run_resumable(cluster, tmp_path):
    store = tmp_path / "runs"
    # a shell's background job: SIGINT ignored from the start
    proc = _sweep(cluster, store, "kshot=1", "--set", "n_iterations=60",
                  preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN))
    holder = _wait_for(lambda: _holder(store), what="a checkpoint of the run")
    proc.send_signal(signal.SIGINT)  # to the sweep alone, as `kill -INT` would
    code, out = _finish(proc, timeout=180)
    assert code == 130, out
    assert out.strip().splitlines()[-1] == \
        "1 runs: 0 completed, 0 failed, 0 skipped, 1 not finished (resumable) (interrupted)"
    (rec,) = load_records(store, status=None)
    assert rec.status == "INTERRUPTED"  # the run got SIGINT and said so in its record
    assert len(rec.metric("loss/q")) < 60
    assert not _alive(holder["run_pid"])
    spec = experiments.RunSpec("nav2d", "smoke", "kshot", 1, (("n_iterations", 60),))
    assert experiments.resumable(spec, store) == rec.path
    lock = experiments.RunLock(spec, store)
    assert lock.acquire(wait=0)  # and the lock was let go
    lock.release()


def test_without_an_address_ray_is_a_private_instance_on_the_loopback(cluster, monkeypatch):
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    with experiments.ray_session(parallel=1) as ray:  # a cluster is up, and is not joined
        address = ray.get_runtime_context().gcs_address
        cpus = ray.cluster_resources()["CPU"]
        node_ip = ray.nodes()[0]["NodeManagerAddress"]
        # its workers keep this process's niceness (Ray's default adds 15)
        worker_nice = ray.get(ray.remote(lambda: os.nice(0)).remote())
    assert worker_nice == os.nice(0)
    assert address.startswith("127.0.0.1:") and address != cluster[0]
    assert (cpus, node_ip) == (1, "127.0.0.1")
    assert not ray.is_initialized()  # and it is shut down at the end


def test_a_private_ray_leaves_no_token_at_home_and_no_session_folder(tmp_path):
    """In a process of its own with an empty home folder (Ray's client keeps the first token
    it loads, so this process's earlier clusters would decide it here)."""
    code = ("import json, kshot_paper.experiments as e\n"
            "with e.ray_session(parallel=1) as ray:\n"
            "    s = e._session_dir(ray)\n"
            "    print(json.dumps([str(s), s.is_dir()]))\n")
    env = {k: v for k, v in os.environ.items() if not k.startswith("RAY_")}
    env["HOME"] = str(tmp_path / "home")
    (tmp_path / "home").mkdir()
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         env=env, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    session, existed = json.loads(out.stdout.strip().splitlines()[-1])
    assert existed and not Path(session).exists()
    assert list((tmp_path / "home").iterdir()) == []


def test_a_run_whose_lock_another_sweep_holds_is_not_started(tmp_path):
    spec = experiments.RunSpec("nav2d", "smoke", "kshot", 1, UPDATES)
    other = experiments.RunLock(spec, tmp_path)
    assert other.acquire()
    try:
        out = experiments.run_one(spec, str(tmp_path), lock_wait=0.5)
    finally:
        other.release()
    assert out == {"status": "busy", "holder": other.holder()}
    assert out["holder"]["pid"] == os.getpid()
    assert not (tmp_path / "logs").exists() and not list(tmp_path.glob("*/run.json"))


def test_the_module_that_ray_workers_import_loads_neither_torch_nor_sacred():
    code = ("import sys, kshot_paper.experiments; "
            "print(sorted({'torch', 'sacred'} & set(sys.modules)))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_a_local_ray_that_misses_rays_startup_timeout_is_started_again(monkeypatch):
    import ray

    calls = []

    def init(**kwargs):
        calls.append(kwargs)
        if len(calls) == 1:
            raise Exception("The current node timed out during startup. This could happen ...")

    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    monkeypatch.setattr(ray, "init", init)
    monkeypatch.setattr(ray, "shutdown", lambda: calls.append("shutdown"))
    with experiments.ray_session(parallel=2):
        pass
    assert [c if c == "shutdown" else c["address"] for c in calls] == \
        ["local", "shutdown", "local", "shutdown"]
    assert calls[2]["num_cpus"] == 2


def test_a_record_name_writes_a_list_update_without_spaces_or_brackets():
    from kshot_paper.experiments import RunSpec

    spec = RunSpec("cheetah_dir", "long", "oracle", 2, (("hidden", [300, 300, 300]),
                                                        ("max_env_steps", 100000)))
    assert spec.name == "oracle_seed2_hidden-300x300x300_max_env_steps-100000"
