"""Sacred records read back for the figures, and the exploration measures of Fig. 3."""

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from kshot_paper import analysis, records


@pytest.fixture(scope="module")
def record_dir(nav2d_smoke_run):
    return nav2d_smoke_run


def test_published_record_has_no_sources_or_checkpoint_and_reads_the_same(record_dir, tmp_path):
    root, _ = record_dir
    (src,) = records.load_records(root)
    assert (root / "_sources").is_dir() and (src.path / "checkpoint.pt").exists()
    dest = records.publish(src.path, tmp_path / "pub" / "1")
    assert sorted(p.name for p in dest.iterdir()) == sorted(
        [records.CHECKSUMS] + [n for n in records.RECORD_FILES if (src.path / n).exists()])
    (pub,) = records.load_records(tmp_path / "pub")
    assert pub.config == src.config and pub.info == src.info and pub.status == src.status
    pd.testing.assert_frame_equal(pub.metrics, src.metrics)
    assert pub.trajectories == src.trajectories
    light = records.load_record(records.publish(src.path, tmp_path / "light", trajectories=False))
    assert light.trajectories is None and light.config == src.config
    with pytest.raises(FileExistsError):
        records.publish(src.path, dest)


def test_a_full_disk_while_publishing_leaves_no_record_and_nothing_half_written(record_dir,
                                                                              tmp_path):
    """A file-size limit below metrics.json's size (as a full disk would, EFBIG for ENOSPC),
    in a subprocess: the publish fails, ``dest`` does not exist and no temp folder is left
    (before, a COMPLETED record without metrics stayed there, which every sweep then skipped)."""
    import subprocess
    import sys

    root, _ = record_dir
    (src,) = records.load_records(root)
    limit = (src.path / "metrics.json").stat().st_size // 2
    assert (src.path / "run.json").stat().st_size < limit
    code = ("import resource, signal, sys\n"
            "from kshot_paper import records\n"
            "signal.signal(signal.SIGXFSZ, signal.SIG_IGN)\n"
            f"resource.setrlimit(resource.RLIMIT_FSIZE, ({limit}, {limit}))\n"
            "try:\n"
            f"    records.publish({str(src.path)!r}, {str(tmp_path / 'pub' / '1')!r})\n"
            "except OSError as err:\n"
            "    sys.exit(f'OSError {err.errno}')\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 1 and "OSError 27" in out.stderr  # EFBIG
    assert list((tmp_path / "pub").iterdir()) == []
    assert records.load_records(tmp_path / "pub", status=None) == []


def test_a_publish_killed_midway_leaves_no_record_and_the_next_one_completes(record_dir,
                                                                             tmp_path,
                                                                             monkeypatch):
    root, _ = record_dir
    (src,) = records.load_records(root)
    real_copy = records.shutil.copy2

    def killed_at_metrics(a, b, *args, **kw):
        if Path(a).name == "metrics.json":
            Path(b).write_bytes(b'{"test/ret')  # part of it, then the kill
            raise KeyboardInterrupt
        return real_copy(a, b, *args, **kw)

    monkeypatch.setattr(records.shutil, "copy2", killed_at_metrics)
    with pytest.raises(KeyboardInterrupt):
        records.publish(src.path, tmp_path / "pub" / "1")
    monkeypatch.undo()
    assert list((tmp_path / "pub").iterdir()) == []
    # a SIGKILL leaves its hidden folder: never read as a record, removed by the next publish
    stale = tmp_path / "pub" / ".1.publishing-killed"
    stale.mkdir()
    for name in ("config.json", "run.json"):
        (stale / name).write_text((src.path / name).read_text())
    assert records.load_records(tmp_path / "pub", status=None) == []
    dest = records.publish(src.path, tmp_path / "pub" / "1")
    assert sorted(p.name for p in (tmp_path / "pub").iterdir()) == ["1"]
    assert records.load_record(dest).status == "COMPLETED"


def test_an_incomplete_published_record_is_moved_aside_not_counted_or_lost(record_dir,
                                                                          tmp_path):
    """A COMPLETED run.json without metrics.json (what a cut copy of older code left) reads
    as BROKEN, never as done; publishing over it keeps it in a hidden folder."""
    root, _ = record_dir
    (src,) = records.load_records(root)
    cut = tmp_path / "pub" / "1"
    cut.mkdir(parents=True)
    for name in ("config.json", "run.json", "info.json"):
        (cut / name).write_text((src.path / name).read_text())
    assert records.load_record(cut, strict=False).status == records.BROKEN
    assert records.load_records(tmp_path / "pub") == []
    records.publish(src.path, cut)
    assert records.load_record(cut).status == "COMPLETED"
    (aside,) = [p for p in (tmp_path / "pub").iterdir() if p.name != "1"]
    assert aside.name.startswith(".1.unfinished-")
    assert sorted(p.name for p in aside.iterdir()) == ["config.json", "info.json", "run.json"]


def _flip(path: Path, at: float) -> None:
    data = bytearray(path.read_bytes())
    if not data:  # an empty cout.txt: one byte more is its change
        return path.write_bytes(b"x")
    i = min(int(at * len(data)), len(data) - 1)
    data[i] ^= 0x20 if chr(data[i]).isalpha() else 0x01
    path.write_bytes(bytes(data))


@pytest.mark.parametrize("at", [0.0, 0.37, 0.99])
def test_a_published_record_with_changed_bytes_is_refused_by_name(record_dir, tmp_path, at):
    """One byte changed in any file of a published record (the checksum file included), at
    its start, middle or end: ``load_record`` names the file, ``load_records`` skips that
    record by name and still loads the rest, and a publish over it moves it aside."""
    root, _ = record_dir
    (src,) = records.load_records(root)
    good = records.publish(src.path, tmp_path / "tree" / "good")
    names = sorted(p.name for p in good.iterdir())
    assert records.CHECKSUMS in names and len(names) >= 6
    for name in names:
        bad = records.publish(src.path, tmp_path / "tree" / "bad")
        _flip(bad / name, at)
        with pytest.raises(records.CorruptRecordError, match=str(bad / name)):
            records.load_record(bad)
        with pytest.warns(records.SkippedRecordWarning, match=f"skipped {bad}"):
            assert [r.path for r in records.load_records(tmp_path / "tree")] == [good]
        records.publish(src.path, bad)  # not complete: moved aside, not counted
        assert records.load_record(bad).status == "COMPLETED"
        for moved in [bad] + list((tmp_path / "tree").glob(".bad.unfinished-*")):
            __import__("shutil").rmtree(moved)


def test_a_record_cut_short_missing_a_file_or_given_one_unsealed_is_refused(record_dir,
                                                                           tmp_path):
    import json
    import shutil

    from kshot_paper import behaviour

    root, _ = record_dir
    (src,) = records.load_records(root)
    dest = tmp_path / "pub" / "1"

    def fresh():
        shutil.rmtree(dest, ignore_errors=True)
        return records.publish(src.path, dest)

    metrics = fresh() / "metrics.json"
    metrics.write_bytes(metrics.read_bytes()[:-1])  # still JSON-like enough to be missed
    with pytest.raises(records.CorruptRecordError, match="metrics.json is corrupt"):
        records.load_record(dest)
    (fresh() / "info.json").unlink()
    with pytest.raises(records.CorruptRecordError, match="info.json is missing"):
        records.load_record(dest)
    (fresh() / "behaviour.json").write_text("{}")
    with pytest.raises(records.CorruptRecordError, match="behaviour.json is not covered"):
        records.load_record(dest)
    (fresh() / records.CHECKSUMS).write_text("not a checksum\n")
    with pytest.raises(records.CorruptRecordError, match=records.CHECKSUMS):
        records.load_record(dest)
    # a tool that adds a file on purpose seals it in, after checking the rest
    behaviour.add_to_record(fresh(), "100", {"reevaluated": True, "tasks": []})
    assert json.loads((dest / "behaviour.json").read_text())["100"]["reevaluated"]
    assert records.load_record(dest).status == "COMPLETED"
    _flip(dest / "config.json", 0.5)
    with pytest.raises(records.CorruptRecordError, match="config.json is corrupt"):
        behaviour.add_to_record(dest, "200", {"reevaluated": True, "tasks": []})
    # what publish writes is sha256sum's own format
    if shutil.which("sha256sum"):
        import subprocess
        out = subprocess.run(["sha256sum", "--check", "--quiet", records.CHECKSUMS],
                             cwd=fresh(), capture_output=True, text=True)
        assert out.returncode == 0, out.stdout + out.stderr


@pytest.mark.parametrize("fault", ["config is a list", "unequal steps and values",
                                   "final_eval is a list", "run.json is a folder",
                                   "config.json cut short"])
def test_one_malformed_record_is_skipped_by_name_and_the_rest_still_load(record_dir, tmp_path,
                                                                         fault):
    import json
    import shutil

    root, _ = record_dir
    (src,) = records.load_records(root)
    good, bad = (records.publish(src.path, tmp_path / "tree" / n) for n in ("good", "bad"))
    # a record without checksums (published before them): its content's own checks name it
    (bad / records.CHECKSUMS).unlink()
    if fault == "config is a list":
        (bad / "config.json").write_text("[]")
    elif fault == "unequal steps and values":
        m = json.loads((bad / "metrics.json").read_text())
        next(iter(m.values()))["values"].pop()
        (bad / "metrics.json").write_text(json.dumps(m))
    elif fault == "final_eval is a list":
        info = json.loads((bad / "info.json").read_text())
        info["final_eval"] = [1.0]
        (bad / "info.json").write_text(json.dumps(info))
    elif fault == "run.json is a folder":
        (bad / "run.json").unlink()
        (bad / "run.json").mkdir()
    else:
        (bad / "config.json").write_text('{"benchmark": "nav')
    with pytest.warns(records.SkippedRecordWarning, match=f"skipped {bad}"):
        loaded = records.load_records(tmp_path / "tree")
    assert [r.path for r in loaded] == [good]
    with pytest.warns(records.SkippedRecordWarning):
        assert len(records.summarize(tmp_path / "tree")) == 1
    if fault != "config.json cut short":
        with pytest.raises(records.MalformedRecordError, match=str(bad)):
            records.load_record(bad)
    shutil.rmtree(tmp_path / "tree")


def test_a_running_record_without_a_heartbeat_is_listed_as_dead(record_dir, tmp_path):
    import json
    from datetime import UTC, datetime, timedelta

    root, _ = record_dir
    (src,) = records.load_records(root)
    dest = records.publish(src.path, tmp_path / "runs" / "1")
    (dest / records.CHECKSUMS).unlink()  # a run folder, as sacred keeps rewriting it
    run = json.loads((dest / "run.json").read_text())
    now = datetime.now(UTC)
    for age, shown in ((timedelta(seconds=30), "RUNNING"),
                       (timedelta(minutes=42), "RUNNING, dead (no heartbeat for 42 min)")):
        run.update(status="RUNNING", heartbeat=(now - age).replace(tzinfo=None).isoformat())
        (dest / "run.json").write_text(json.dumps(run))
        rec = records.load_record(dest)
        assert records.shown_status(rec, now=now) == shown
    assert records.summarize(tmp_path / "runs")["status"].iloc[0].startswith("RUNNING, dead")


def test_records_cli_on_a_missing_or_empty_folder_exits_2_with_a_message(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        records.main([str(tmp_path / "nonexistent")])
    assert exc.value.code == 2 and "nonexistent is not a folder" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        records.main([str(tmp_path)])
    assert exc.value.code == 2 and "no sacred run record" in capsys.readouterr().err


def test_records_cli_prints_one_line_per_run(record_dir, capsys):
    root, run = record_dir
    assert records.main([str(root)]) == 0
    out = capsys.readouterr().out.splitlines()
    assert len(out) == 2 and "COMPLETED" in out[1] and "nav2d" in out[1]


def test_record_round_trips_config_metrics_info_and_trajectories(record_dir):
    root, run = record_dir
    (rec,) = records.load_records(root)
    assert rec.config["seed"] == run.config["seed"]
    assert rec.info["final_eval"]["test/return"] == pytest.approx(run.result)
    curve = rec.metric("test/return")
    assert curve.value.iloc[-1] == pytest.approx(run.result)
    assert list(curve.step) == sorted(curve.step)  # steps are environment steps, increasing
    assert len(rec.trajectories) == run.config["n_eval_tasks"]
    first = rec.trajectories[0]
    assert len(first["trials"]) == run.config["trials"]
    assert len(first["test"]["obs"]) == run.config["horizon"] + 1
    assert first["test"]["return"] == pytest.approx(sum(first["test"]["rewards"]))


def test_final_table_and_summary_report_each_run(record_dir):
    root, run = record_dir
    recs = records.load_records(root)
    table = records.final_table(recs)
    assert table.loc[0, "mean"] == pytest.approx(run.result)
    assert table.loc[0, "adaptation_steps_per_task"] == run.config["trials"] * run.config[
        "horizon"]
    summary = records.summarize(root)
    assert summary.loc[0, "status"] == "COMPLETED"
    md = records.markdown(table)
    assert md.splitlines()[1].startswith("| ---") and len(md.splitlines()) == 3


@pytest.mark.parametrize("name", ["run.json", "metrics.json", "info.json"])
def test_a_run_killed_mid_write_reads_as_broken_and_never_as_completed(record_dir, tmp_path,
                                                                       name):
    import shutil

    from kshot_paper import experiments

    root, _ = record_dir
    (src,) = records.load_records(root)
    run = tmp_path / "runs" / "7"
    shutil.copytree(src.path, run)
    assert records.load_record(run).status == "COMPLETED"
    text = (run / name).read_text()
    (run / name).write_text(text[: len(text) // 3])  # what a SIGKILL mid-rewrite leaves
    with pytest.raises(ValueError, match=f"{name} is not valid JSON"):
        records.load_record(run)
    assert records.load_records(tmp_path / "runs") == []
    (broken,) = records.load_records(tmp_path / "runs", status=None)
    assert broken.status == records.BROKEN and broken.config == src.config
    spec = experiments.RunSpec("nav2d", "smoke", "kshot", 1)
    assert experiments.existing(spec, tmp_path / "runs") is None
    assert experiments.resumable(spec, tmp_path / "runs") == run  # its checkpoint resumes it


def test_load_record_names_the_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="config.json"):
        records.load_record(tmp_path)


def test_quadrants_follow_the_nearest_corner_goal():
    assert [analysis.quadrant(p) for p in ([1, 1], [-1, 1], [-1, -1], [1, -1])] == [0, 1, 2, 3]


def test_heads_into_uses_the_farthest_point_and_ignores_the_zero_area():
    out_and_back = np.array([[0, 0], [0.5, 0.5], [1.0, 1.0], [0.2, -0.1]])
    assert analysis.heads_into(out_and_back) == 0
    assert analysis.heads_into(np.array([[0, 0], [0.1, -0.1], [0.2, 0.1]])) is None


def test_exploration_summary_counts_distinct_trials_and_test_in_goal():
    def ep(*xy):
        return {"obs": [[0.0, 0.0, 1.0], *[[x, y, 0.0] for x, y in xy]]}

    structured = {"task": {"goal": [-2.0, -2.0]},
                  "trials": [ep((2, 2)), ep((-2, 2)), ep((2, -2))], "test": ep((-2, -2))}
    repeated = {"task": {"goal": [2.0, 2.0]},
                "trials": [ep((2, 2)), ep((2, 2)), ep((-2, 2))], "test": ep((2, 2))}
    s = analysis.exploration_summary([structured, repeated])
    assert s == {"distinct_trials": 0.5, "test_in_goal": 1.0, "structured": 0.5, "tasks": 2}
    assert isinstance(analysis.exploration_table([]), pd.DataFrame)


def test_entered_quadrants_lists_first_entries_outside_the_zero_area_in_order():
    path = np.array([[0, 0], [0.3, 0.1], [0.6, 0.2], [0.1, 0.1], [-0.4, -0.4], [0.7, 0.1]])
    # (0.3, 0.1) is in the zero area; quadrant 0 is entered again at the end: listed once
    assert analysis.entered_quadrants(path) == [0, 2]
    # a point on the positive y axis outside the zero area is in quadrants 0 and 1
    assert analysis.entered_quadrants(np.array([[0, 0], [0.0, 0.8]])) == [0, 1]


def test_search_summary_finds_the_trial_of_discovery_and_revisits():
    def ep(*xy):
        return {"obs": [[0.0, 0.0, 1.0], *[[x, y, 0.0] for x, y in xy]]}

    # within trial 1: quadrant 0 (empty), then 1 (empty), then the goal's 2: found in trial 1
    within = {"task": {"goal": [-2.0, -2.0]}, "trials": [ep((1, 1), (-1, 1), (-1, -1))] * 3,
              "test": ep((-2, -2))}
    # trial 1 and trial 2 both try the empty quadrant 0 (a revisit), trial 3 finds the goal;
    # the test ends elsewhere
    forgets = {"task": {"goal": [2.0, -2.0]},
               "trials": [ep((1, 1)), ep((1, 1)), ep((1, -1))], "test": ep((1, 1))}
    never = {"task": {"goal": [2.0, 2.0]}, "trials": [ep((-1, -1))] * 3, "test": ep((-2, -2))}
    s = analysis.search_summary([within, forgets, never])
    assert s["found"] == 2 / 3 and s["found_in_trial_1"] == 1 / 3
    assert s["empty_before_goal"] == 1.5  # 2 empty quadrants, then 1
    assert s["revisits_before_goal"] == 0.5
    assert s["found_and_test_in_goal"] == 1 / 3 and s["tasks"] == 3
    assert s["systematic"] == 1 / 3  # only `within`: `forgets` revisited, `never` never found
    # found in trial 1 and the test goes there, but trial 2 wanders off: not systematic
    wanders = {"task": {"goal": [2.0, 2.0]}, "trials": [ep((1, 1)), ep((-1, 1)), ep((1, 1))],
               "test": ep((2, 2))}
    s = analysis.search_summary([within, wanders])
    assert s["found_and_test_in_goal"] == 1.0 and s["systematic"] == 0.5
    assert set(analysis.search_table([]).columns) >= {"found", "found_and_test_in_goal",
                                                      "systematic"}


def test_aligned_curves_put_each_evaluation_of_a_method_at_its_seeds_mean_steps():
    def rec(seed, steps, method="kshot"):
        m = pd.DataFrame({"name": "test/return", "step": steps, "value": [1.0] * len(steps)})
        return records.Record(path=Path(f"/x/{seed}{method}"), info={}, status="COMPLETED",
                              config={"seed": seed, "method": method, "adaptation": "none",
                                      "benchmark": "ant_dir"}, metrics=m, trajectories=None)

    runs = [rec(1, [100, 250]), rec(2, [140, 350]), rec(1, [10, 20], method="random")]
    raw, aligned = records.curves(runs), records.curves(runs, align=True)
    assert list(raw.env_steps) == [100, 250, 140, 350, 10, 20]
    assert list(aligned.env_steps) == [120, 300, 120, 300, 10, 20]  # methods stay apart
    assert list(aligned.evaluation) == [0, 1, 0, 1, 0, 1]


def test_critic_check_figure_draws_q_and_return_per_seed_that_logged_them():
    from kshot_paper import plots

    def rec(seed, with_check):
        rows = [("test/return", 10 * k, 0.5 * k) for k in range(1, 4)]
        if with_check:
            rows += [(n, s, v) for s in range(0, 40, 4)
                     for n, v in (("critic/q_test", 1.0 + s), ("critic/return_test", -2.0))]
        m = pd.DataFrame(rows, columns=["name", "step", "value"])
        return records.Record(path=Path(f"/x/{seed}"), info={}, status="COMPLETED",
                              config={"seed": seed, "method": "kshot", "adaptation": "reparam",
                                      "benchmark": "nav2d"}, metrics=m, trajectories=None)

    fig = plots.critic_check_figure([rec(2, True), rec(1, False)], window=1)
    left, right = fig.axes
    assert len(left.lines) == 2 and len(right.lines) == 1  # seed 1 logged no critic check
    q, ret = (line.get_ydata() for line in left.lines)
    assert list(q) == [1.0 + s for s in range(0, 40, 4)] and set(ret) == {-2.0}
    assert [t.get_text() for t in left.get_legend().get_texts()] == ["seed 2: Q",
                                                                     "seed 2: soft return"]


def test_heads_into_uses_the_environments_zero_area(monkeypatch):
    """The analysis reads nav2d's own zero-reward area, not a copy of its radius."""
    from kshot_paper.envs import nav2d

    path = np.array([[0.0, 0.0], [0.3, 0.3], [0.5, 0.4]])  # ‖p‖₁ reaches 0.9
    assert analysis.heads_into(path) == 0
    monkeypatch.setattr(nav2d, "ZERO_AREA_RADIUS", 1.0)
    assert analysis.heads_into(path) is None


def test_a_run_kept_at_another_step_size_than_its_presets_says_so_in_its_label():
    from kshot_paper.config import preset_inner_lr

    long = {"benchmark": "cheetah_dir", "preset": "long", "method": "kshot",
            "adaptation": "reparam"}
    now = preset_inner_lr("cheetah_dir", "long", "reparam")
    assert records.method_label({**long, "inner_lr": now}) == "K-shot (reparam, eq. 17)"
    assert records.method_label({**long, "inner_lr": 0.1}).endswith(", β = 0.1") and now != 0.1
    score = {**long, "adaptation": "score"}
    assert records.method_label({**score, "inner_lr": preset_inner_lr(
        "cheetah_dir", "long", "score")}) == "score function (eq. 12)"
    quick = {**long, "preset": "quick", "inner_lr": 0.1}
    assert records.method_label(quick) == "K-shot (reparam, eq. 17)"
    assert records.method_label({**long, "adaptation": "none", "inner_lr": 0.1}) == \
        "context only (no adaptation)"


def test_every_method_a_sweep_trains_has_its_names_in_the_one_table():
    from kshot_paper import budgets, experiments
    from kshot_paper.records import METHOD_NAMES, SHORT_LABELS

    for name in experiments.METHODS:
        cfg = experiments.expected_config(experiments.RunSpec("cheetah_dir", "quick", name, 1))
        assert (cfg["method"], cfg["adaptation"]) in METHOD_NAMES, name
    assert budgets.SHORT_LABELS is SHORT_LABELS


def test_the_adaptations_table_and_the_estimators_name_the_same_steps():
    """Every adaptation with a step size has an estimator of its gradient and the others none,
    so a new estimator is its Estimator (adaptation.py) and its Adaptation (rules.py)."""
    from kshot_paper.adaptation import ESTIMATORS
    from kshot_paper.config import resolved_config
    from kshot_paper.rules import ADAPTATIONS

    stepping = {name for name, a in ADAPTATIONS.items() if a.step_size_key is not None}
    assert stepping == set(ESTIMATORS) and "none" in ADAPTATIONS
    for name in ADAPTATIONS:
        assert resolved_config(["cheetah_dir", "quick"], {"adaptation": name})["adaptation"] == name
