"""Batches across sessions: skip what is committed, resume what was killed, publish what ends."""

import json
import shutil
from pathlib import Path

import pytest

from kshot_paper import experiments, records
from kshot_paper.checkpoint import CHECKPOINT_NAME
from kshot_paper.records import Record, load_records


@pytest.fixture(scope="module")
def grid(tmp_path_factory):
    """Two smoke runs (method and random) trained once into ``runs``, published to ``pub``."""
    root = tmp_path_factory.mktemp("grid")
    smoke = experiments.Grid("cheetah_dir", "smoke", {"kshot": 1, "random": 1})
    recs = experiments.run_grid(smoke, runs_dir=root / "runs", publish_dir=root / "pub")
    return root, recs


def test_published_records_drop_checkpoints_trajectories_and_machine_paths(grid):
    root, recs = grid
    assert {r.status for r in recs} == {"COMPLETED"}
    assert all(r.path.parent == root / "pub" for r in recs)  # the published copies are returned
    for rec in load_records(root / "runs"):
        assert (rec.path / CHECKPOINT_NAME).exists()  # the scratch copy keeps its checkpoint
    for name in ("kshot_seed1", "random_seed1"):
        pub = root / "pub" / name
        assert sorted(p.name for p in pub.iterdir()) == [  # MuJoCo keeps the measures
            "SHA256SUMS", "behaviour.json", "config.json", "cout.txt", "info.json",
            "metrics.json", "run.json"]
        text = "".join((pub / f).read_text() for f in ("config.json", "run.json", "info.json"))
        assert str(root) not in text
        info = json.loads((pub / "info.json").read_text())
        assert len(info["code"]["commit"]) == 40  # the commit that produced it
    published = load_records(root / "pub")
    assert sorted(r.config["method"] for r in published) == ["kshot", "random"]
    assert {r.info["final_eval"]["test/return"] for r in published} == \
        {r.info["final_eval"]["test/return"] for r in recs}


def test_a_committed_record_is_never_trained_again(grid, tmp_path):
    root, _ = grid
    # a fresh scratch folder: only the published records say the runs are done
    smoke = experiments.Grid("cheetah_dir", "smoke", {"kshot": 1, "random": 1})
    recs = experiments.run_grid(smoke, runs_dir=tmp_path / "runs", publish_dir=root / "pub",
                                train=False)
    assert all(r.path.parent == root / "pub" for r in recs)
    assert not list((tmp_path / "runs").glob("*/run.json"))


def test_a_killed_run_resumes_from_its_checkpoint(grid, tmp_path):
    root, _ = grid
    killed = load_records(root / "runs", method="kshot")[0]
    # what a SIGKILL leaves: the record says RUNNING and the last checkpoint is on disk
    scratch = tmp_path / "runs"
    scratch.mkdir()
    copy = scratch / "1"
    copy.mkdir()
    for f in killed.path.iterdir():
        (copy / f.name).write_bytes(f.read_bytes())
    run_json = json.loads((copy / "run.json").read_text())
    run_json["status"] = "RUNNING"
    (copy / "run.json").write_text(json.dumps(run_json))
    spec = experiments.RunSpec("cheetah_dir", "smoke", "kshot", 1)
    assert experiments.resumable(spec, scratch) == copy
    experiments.run_grid(experiments.Grid("cheetah_dir", "smoke", {"kshot": 1}),
                         runs_dir=scratch, publish_dir=tmp_path / "pub")
    new = experiments.existing(spec, scratch)
    assert new.path == scratch / "2"
    assert new.info["resumed_from"]["path"] == str(copy)
    assert new.info["resumed_from"]["iteration"] == killed.config["n_iterations"]
    old = killed.metric("test/return")
    assert new.metric("test/return").iloc[: len(old)].equals(old)  # history re-logged
    assert (tmp_path / "pub" / "kshot_seed1" / "config.json").exists()
    assert load_records(tmp_path / "pub")[0].info["resumed_from"]["path"] == "1"
    for f in (tmp_path / "pub" / "kshot_seed1").iterdir():
        assert str(tmp_path) not in f.read_text(), f.name


def test_bad_method_words_are_refused_before_any_work():
    with pytest.raises(SystemExit, match="kshot=0"):
        experiments.main(["--benchmark", "cheetah_dir", "--preset", "smoke", "kshot=0"])
    with pytest.raises(SystemExit, match="magic=2"):
        experiments.main(["--benchmark", "cheetah_dir", "--preset", "smoke", "magic=2"])


def test_a_preset_the_benchmark_lacks_is_refused_before_any_run(tmp_path, capsys):
    with pytest.raises(SystemExit):
        experiments.main(["--benchmark", "nav2d", "--preset", "long", "--plan",
                          "--store", str(tmp_path / "runs")])
    err = capsys.readouterr().err
    assert "--preset 'long' is not allowed with --benchmark 'nav2d'" in err
    assert "['smoke', 'quick', 'paper']" in err and not (tmp_path / "runs").exists()


@pytest.mark.parametrize("key", ["seed", "method"])
def test_a_sweep_refuses_to_set_what_each_run_sets_itself(tmp_path, capsys, key):
    """--set seed=7 used to train seed 7 for every spec and then report each as missing."""
    with pytest.raises(SystemExit):
        experiments.main(["--benchmark", "cheetah_dir", "--preset", "smoke", "kshot=2",
                          "--set", f"{key}=7", "--store", str(tmp_path / "runs")])
    err = capsys.readouterr().err
    assert f"--set {key}=... is not allowed" in err and "NAME=SEEDS" in err
    assert not (tmp_path / "runs").exists()


def test_long_and_strong_default_batches_meet_the_seed_counts():
    assert experiments.default_methods("long") == {"kshot": 3, "none": 3, "oracle": 2,
                                                   "random": 2, "score": 1}
    # the random policy learns nothing: a stronger learner needs no random runs of its own
    assert experiments.default_methods("strong") == {"kshot": 3, "none": 3, "oracle": 2,
                                                     "score": 1}


def test_publish_refuses_an_unfinished_run(grid, tmp_path):
    root, recs = grid
    rec = recs[0]
    rec.status = "FAILED"
    try:
        with pytest.raises(ValueError, match="FAILED"):
            experiments.publish(rec, tmp_path / "x")
    finally:
        rec.status = "COMPLETED"
    assert not Path(tmp_path / "x").exists()


def test_a_completed_run_missing_from_the_published_records_is_published(grid, tmp_path):
    # a batch stopped between a run's end and its publication: the next one publishes it
    root, _ = grid
    pub = tmp_path / "pub"
    shutil.copytree(root / "pub", pub)
    shutil.rmtree(pub / "random_seed1")
    smoke = experiments.Grid("cheetah_dir", "smoke", {"kshot": 1, "random": 1})
    recs = experiments.run_grid(smoke, runs_dir=root / "runs", publish_dir=pub, train=False)
    assert [r.path for r in recs] == [pub / "kshot_seed1", pub / "random_seed1"]
    assert (pub / "random_seed1" / "metrics.json").read_text() == \
        (root / "pub" / "random_seed1" / "metrics.json").read_text()


def test_a_record_of_another_config_is_refused_before_anything_runs(grid, tmp_path, capsys):
    """A preset changed since a record was published: the sweep names the folder and the keys,
    and neither skips the spec on the old record nor trains anything."""
    root, _ = grid
    pub = tmp_path / "pub"
    shutil.copytree(root / "pub" / "kshot_seed1", pub / "kshot_seed1")
    spec = experiments.RunSpec("cheetah_dir", "smoke", "kshot", 1)
    expected = experiments.expected_config(spec)
    assert experiments.existing(spec, pub, expected) is not None  # the same config: done
    config = json.loads((pub / "kshot_seed1" / "config.json").read_text())
    config["inner_lr"] = expected["inner_lr"] / 10  # as if trained under an older preset
    (pub / "kshot_seed1" / "config.json").write_text(json.dumps(config))
    records.reseal(pub / "kshot_seed1", "config.json")
    assert experiments.existing(spec, pub) is not None  # the method and seed still match
    assert experiments.existing(spec, pub, expected) is None
    old, new = config["inner_lr"], expected["inner_lr"]
    assert experiments.config_differences(config, expected) == {"inner_lr": (old, new)}
    store = tmp_path / "runs"
    with pytest.raises(experiments.StaleRecordError,
                       match=rf"kshot_seed1: inner_lr: {old!r} -> {new!r}"):
        experiments.sweep([spec], store, pub)
    assert not store.exists()  # refused before the store or Ray was touched
    code = experiments.main(["--benchmark", "cheetah_dir", "--preset", "smoke", "kshot=1",
                             "--store", str(store), "--publish-dir", str(pub)])
    assert code == 2 and "nothing was run" in capsys.readouterr().err
    assert not store.exists()


def test_keys_only_one_config_holds_and_run_local_keys_are_not_differences():
    assert experiments.config_differences(
        {"seed": 1, "device": "cpu", "progress": True, "old_key": 3, "layers": [2, 3]},
        {"seed": 1, "device": "cuda", "progress": False, "new_key": 4, "layers": (2, 3)}) == {}
    assert experiments.config_differences({"seed": 1}, {"seed": 2}) == {"seed": (1, 2)}


def test_a_step_size_is_a_difference_only_between_runs_that_take_the_step():
    old = {"adaptation": "none", "inner_lr": 0.1, "first_order": False, "seed": 1}
    now = {"adaptation": "none", "inner_lr": 0.03, "first_order": True, "seed": 1}
    assert experiments.config_differences(old, now) == {}
    stepping = {**old, "adaptation": "reparam"}
    assert experiments.config_differences(stepping, {**now, "adaptation": "reparam"}) == {
        "first_order": (False, True), "inner_lr": (0.1, 0.03)}
    # a method change is still seen, step size and all
    assert set(experiments.config_differences(old, {**now, "adaptation": "reparam"})) == {
        "adaptation", "first_order", "inner_lr"}


def test_a_long_sweep_trains_each_adaptation_at_the_presets_step_size():
    from kshot_paper.config import PRESETS

    long = PRESETS["cheetah_dir"]["long"]
    score = experiments.RunSpec("cheetah_dir", "long", "score", 1)
    kshot = experiments.RunSpec("cheetah_dir", "long", "kshot", 1)
    assert experiments.expected_config(score)["inner_lr"] == long["score_inner_lr"]
    assert experiments.expected_config(kshot)["inner_lr"] == long["inner_lr"]
    # the 0.1 runs, published under the name a sweep with --set inner_lr=0.1 gives them
    old = experiments.RunSpec("cheetah_dir", "long", "kshot", 1, (("inner_lr", 0.1),))
    assert old.name == "kshot_seed1_inner_lr-0.1"
    assert experiments.expected_config(old)["inner_lr"] == 0.1


def test_plan_says_what_a_sweep_would_do_and_changes_nothing(grid, tmp_path, capsys):
    root, recs = grid
    killed = load_records(root / "runs", method="kshot")[0]
    store = tmp_path / "runs"
    copy = store / "1"
    copy.mkdir(parents=True)
    for f in killed.path.iterdir():
        (copy / f.name).write_bytes(f.read_bytes())
    run_json = json.loads((copy / "run.json").read_text())
    run_json["status"] = "INTERRUPTED"
    (copy / "run.json").write_text(json.dumps(run_json))
    pub = tmp_path / "pub"
    shutil.copytree(root / "pub" / "random_seed1", pub / "random_seed1")
    specs = [experiments.RunSpec("cheetah_dir", "smoke", m, s)
             for m, s in (("kshot", 1), ("random", 1), ("oracle", 1))]
    before = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*"))
    rows = {r["run"]: r for r in experiments.plan(specs, store, pub)}
    assert sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*")) == before
    assert rows["kshot_seed1"]["state"] == "resume"
    assert rows["kshot_seed1"]["where"] == str(copy)
    assert rows["kshot_seed1"]["env_steps"] == int(killed.metric("test/return")["step"].max())
    assert rows["random_seed1"]["state"] == "committed"
    assert rows["oracle_seed1"]["state"] == "new" and rows["oracle_seed1"]["minutes"] is None
    # only COMPLETED records time a method: the interrupted copy does not
    assert rows["kshot_seed1"]["minutes"] is None
    assert rows["random_seed1"]["minutes"] == pytest.approx(
        experiments.training_minutes(load_records(pub)[0]), abs=0.05)
    # a sweep holding the lock makes the checkpointed run "running", not "resume"
    lock = experiments.RunLock(specs[0], store)
    assert lock.acquire()
    try:
        assert experiments.plan(specs[:1], store, pub)[0]["state"] == "running"
    finally:
        lock.release()
    assert experiments.plan(specs[:1], store, pub)[0]["state"] == "resume"
    text = experiments.format_plan(list(rows.values()))
    assert text.splitlines()[-1] == "1 of 3 runs done, 2 left"
    assert experiments.main(["--benchmark", "cheetah_dir", "--preset", "smoke", "--plan",
                             "kshot=1", "--store", str(store), "--publish-dir", str(pub)]) == 0
    out = capsys.readouterr().out
    assert "kshot_seed1" in out and "resumes at" in out


def test_a_resumed_runs_time_is_scaled_to_the_whole_run(grid, tmp_path):
    root, _ = grid
    rec = load_records(root / "pub", method="kshot")[0]
    whole = experiments.training_minutes(rec)
    assert whole is not None and whole > 0
    n = rec.config["n_iterations"]
    half = Record(rec.path, rec.config, {**rec.info, "resumed_from": {
        "iteration": n // 2, "path": "1"}}, rec.status, rec.metrics, None)
    assert experiments.training_minutes(half) == pytest.approx(whole * n / (n - n // 2))


def test_a_run_in_progress_is_timed_by_its_own_evaluations_and_given_the_minutes_left(tmp_path):
    run = tmp_path / "7"
    run.mkdir()
    (run / "run.json").write_text(json.dumps({"start_time": "2026-01-01T00:00:00",
                                              "status": "RUNNING"}))
    # a resumed run: its replayed evaluations carry the resume's time, then its own follow
    curve = {"steps": [1000, 3000, 5000, 9000],
             "timestamps": ["2026-01-01T00:00:01", "2026-01-01T00:00:01",
                            "2026-01-01T00:02:00", "2026-01-01T00:04:00"],
             "values": [0.0, 1.0, 2.0, 3.0]}
    (run / "metrics.json").write_text(json.dumps({"test/return": curve}))
    assert experiments.steps_per_minute(run) == pytest.approx(2000.0)  # 4000 steps in 2 min
    (run / "metrics.json").write_text('{"test/return": {"steps": [1')  # cut short mid-write
    assert experiments.steps_per_minute(run) is None
    row = {"run": "kshot_seed1", "state": "running", "where": str(run), "env_steps": 9000,
           "minutes": 300.0, "cpu": "x", "rate": 2000.0, "budget": 10_000}
    assert experiments._minutes_left(row) == pytest.approx(0.5)  # its rate, not 300 min
    resume = dict(row, state="resume", rate=None, env_steps=2500)
    assert experiments._minutes_left(resume) == pytest.approx(225.0)  # 3/4 of a full run
    assert experiments._minutes_left(dict(resume, budget=None)) is None
    row["left"], resume["left"] = 0.5, 225.0
    text = experiments.format_plan([row, resume])
    assert "2.0 k env steps a minute, about 0 min left" in text.splitlines()[0]
    assert "a full run took 300 min on x, about 225 min left" in text.splitlines()[1]


def test_the_temp_file_of_a_run_killed_in_its_first_save_is_removed_when_the_spec_restarts(
        tmp_path):
    """Such a run has no checkpoint, so nothing resumed it and no later save removed its temp
    file; the sweep that starts the spec afresh does, and leaves resumable runs alone."""
    spec = experiments.RunSpec("cheetah_dir", "smoke", "kshot", 1, ())
    cfg = {**spec.config_match(), "trials": 2, "horizon": 20}
    for run, has_checkpoint in (("1", False), ("2", True)):
        d = tmp_path / run
        d.mkdir()
        (d / "config.json").write_text(json.dumps(cfg))
        (d / "run.json").write_text(json.dumps({"status": "RUNNING"}))
        (d / ".checkpoint-killed.tmp").write_bytes(b"partial")
        if has_checkpoint:
            (d / CHECKPOINT_NAME).write_bytes(b"")
    removed = experiments.remove_dead_temps(spec, tmp_path)
    assert removed == [tmp_path / "1" / ".checkpoint-killed.tmp"]
    assert (tmp_path / "2" / ".checkpoint-killed.tmp").exists()  # its resume removes it


def test_sweep_progress_counts_runs_and_estimates_what_is_left():
    now = [0.0]
    p = experiments.SweepProgress(5, 2, [30.0, None, 10.0, 20.0], clock=lambda: now[0])
    # 5 runs on 2 slots are 3 waves of the recorded median, 20 min
    assert p.start_line() == ("training 5 runs, 2 at a time; about 60 min (recorded runs "
                              "took 20 min each)")
    now[0] = 600.0
    # two runs started together: a's 10 min say the other ends now, runs 3 and 4 take the
    # slots now and run 5 follows one of them: 20 min (not 4 runs × 10 min one after another)
    assert p.finished("a", "test return 1.00") == ("[1/5] a: test return 1.00 (10 min in; "
                                                   "about 20 min left)")
    now[0] = 900.0
    # b took 15 (mean 12.5): run 3 (from 10 min) ends at 22.5, run 4 (from 15) at 27.5, and
    # run 5 follows run 3 to 35, 20 min from now
    assert p.finished("b", "x").endswith("(15 min in; about 20 min left)")
    for name in "cde":
        line = p.finished(name, "x")
    assert line.startswith("[5/5] e") and line.endswith("the last one)")
    together = experiments.SweepProgress(2, 2, clock=lambda: now[0])
    now[0] = 900.0 + 87 * 60  # the other of two runs started together is due as well
    assert together.finished("f", "x").endswith("(87 min in; the rest due about now)")
    fresh = experiments.SweepProgress(1, 4)
    assert fresh.slots == 1 and "first run to finish sets the estimate" in fresh.start_line()
    with pytest.raises(ValueError, match="total=0"):
        experiments.SweepProgress(0, 2)
