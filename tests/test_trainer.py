"""Algorithm 1 end to end at the smoke preset: budgets, references, determinism, resume, faults."""

import copy
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from kshot_paper.checkpoint import CheckpointError, load_checkpoint
from kshot_paper.train import ex
from kshot_paper.trainer import ConfigError, KShotTrainer, NonFiniteError

ROOT = Path(__file__).resolve().parents[1]
QUIET = {"progress": False}


def run(*named, **updates):
    return ex.run(named_configs=list(named), config_updates={**QUIET, **updates},
                  options={"--loglevel": "ERROR"})


@pytest.mark.parametrize("bench", ["nav2d", "cheetah_dir", "cheetah_vel", "ant_dir"])
def test_each_benchmark_runs_at_smoke_with_the_k_shot_budget(bench):
    r = run(bench, "smoke")
    cfg = r.config
    assert r.status == "COMPLETED"
    assert isinstance(r.result, float)
    per_iter = cfg["n_tasks"] * (cfg["trials"] + 1) * cfg["horizon"]
    steps = r.info["env_steps"]
    # Ant may terminate early; the others take exactly N·(K+1)·H steps per iteration.
    if bench == "ant_dir":
        assert 0 < steps <= cfg["n_iterations"] * per_iter
    else:
        assert steps == cfg["n_iterations"] * per_iter
    assert r.info["adaptation_steps_per_task"] == cfg["trials"] * cfg["horizon"]
    assert set(r.info["final_eval"]) >= {"test/return", "test/return_unadapted", "trial/return_1"}


@pytest.mark.parametrize("named,updates", [
    ((), {"adaptation": "score"}),
    ((), {"adaptation": "none"}),
    ((), {"outer_estimator": "reinforce"}),
    ((), {"first_order": True}),
    ((), {"twin_q": True}),
    (("oracle",), {}),
    (("random",), {}),
])
def test_every_reference_runs_through_the_same_loop(named, updates):
    r = run("nav2d", "smoke", *named, **updates)
    assert r.status == "COMPLETED" and r.result == r.info["final_eval"]["test/return"]


def test_adaptation_none_keeps_theta_and_reparam_moves_it():
    """θ' = θ for the context-only baseline; eq. (17)'s step changes the policy."""
    for adaptation, moved in (("none", False), ("reparam", True)):
        cfg = ex.run(named_configs=["nav2d", "smoke"], config_updates={
            **QUIET, "adaptation": adaptation, "n_iterations": 1}, options={"--loglevel": "ERROR"}
        ).config
        tr = KShotTrainer(dict(cfg))
        tasks = tr.sample_tasks(cfg["n_tasks"])
        trial, _ = tr.sample_trials(tr.envs, tasks)
        # give Q a slope in the action so the soft value has a non-zero gradient
        params = tr.adapt(trial)
        theta = dict(tr.policy.named_parameters())
        diff = max(float((params[k] - v).abs().max()) for k, v in theta.items())
        assert (diff > 0) == moved


def test_same_seed_gives_identical_metrics_and_other_seed_differs():
    a, b, c = run("nav2d", "smoke", seed=3), run("nav2d", "smoke", seed=3), run("nav2d", "smoke",
                                                                               seed=4)
    ma, mb, mc = (r.info["final_eval"] for r in (a, b, c))
    assert ma == mb
    assert ma != mc


def test_bad_config_is_rejected_before_any_work_with_key_value_and_allowed():
    cases = {"trials": 0, "horizon": -1, "n_tasks": 0, "benchmark": "pong",
             "adaptation": "magic", "policy_lr": float("nan"), "critic_lr": -1.0}
    for key, value in cases.items():
        with pytest.raises(ConfigError) as err:
            run("nav2d", "smoke", **{key: value})
        assert key in str(err.value) and repr(value) in str(err.value)


def test_failed_run_is_recorded_as_failed(tmp_path):
    from sacred.observers import FileStorageObserver

    obs = FileStorageObserver(str(tmp_path))
    ex.observers.append(obs)
    try:
        with pytest.raises(ConfigError):
            run("nav2d", "smoke", trials=0)
    finally:
        ex.observers.remove(obs)
    record = json.loads(next(tmp_path.glob("*/run.json")).read_text())
    assert record["status"] == "FAILED"
    assert "trials=0" in "".join(record["fail_trace"])


def test_non_finite_loss_stops_the_run_keeps_last_good_checkpoint_and_fails_the_record(
        tmp_path, monkeypatch):
    """A NaN in the critic after iteration 2: the run stops at iteration 3 naming the critic
    update, the checkpoint of iteration 2 stays, and the record says FAILED."""
    from sacred.observers import FileStorageObserver

    original = KShotTrainer.iterate

    def poisoned(self):
        if self.iteration == 2:
            with torch.no_grad():
                next(self.q_net.parameters()).fill_(float("nan"))
        return original(self)

    monkeypatch.setattr(KShotTrainer, "iterate", poisoned)
    obs = FileStorageObserver(str(tmp_path / "runs"))
    ex.observers.append(obs)
    try:
        with pytest.raises(NonFiniteError, match="non-finite .* in the (critic|meta|adaptation)"):
            run("nav2d", "smoke", n_iterations=5, checkpoint_every=1, eval_every=10)
    finally:
        ex.observers.remove(obs)
    run_dir = next((tmp_path / "runs").glob("[0-9]*"))
    record = json.loads((run_dir / "run.json").read_text())
    assert record["status"] == "FAILED"
    assert "NonFiniteError" in "".join(record["fail_trace"])
    state = torch.load(run_dir / "checkpoint.pt", weights_only=False)
    assert state["trainer"]["iteration"] == 2
    assert all(torch.isfinite(v).all() for v in state["trainer"]["q_net"].values())


def test_missing_or_corrupt_checkpoint_gives_a_clear_error_and_writes_nothing(tmp_path):
    with pytest.raises(CheckpointError, match="no checkpoint"):
        run("nav2d", "smoke", resume=str(tmp_path))
    (tmp_path / "checkpoint.pt").write_bytes(b"not a checkpoint")
    before = sorted(p.name for p in tmp_path.iterdir())
    with pytest.raises(CheckpointError, match="corrupt|not a kshot_paper"):
        run("nav2d", "smoke", resume=str(tmp_path))
    assert sorted(p.name for p in tmp_path.iterdir()) == before
    assert (tmp_path / "checkpoint.pt").read_bytes() == b"not a checkpoint"


def test_resume_refuses_a_different_config(tmp_path):
    run("nav2d", "smoke", checkpoint_dir=str(tmp_path), n_iterations=1)
    with pytest.raises(CheckpointError, match="seed"):
        load_checkpoint(tmp_path, {**torch.load(tmp_path / "checkpoint.pt",
                                                weights_only=False)["config"], "seed": 99})


def _metrics(run_dir: Path) -> dict:
    return json.loads((run_dir / "metrics.json").read_text())


def _strip_timestamps(m: dict) -> dict:
    return {k: {"steps": v["steps"], "values": v["values"]} for k, v in m.items()}


def test_kill_and_resume_same_config_matches_uninterrupted(tmp_path):
    """SIGKILL a run mid-way, resume it from its run directory: metrics identical to a run
    that was never interrupted (same seed, same config)."""
    args = ["nav2d", "smoke", "seed=5", "n_iterations=30", "checkpoint_every=2", "eval_every=2",
            "progress=False"]
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    py = [sys.executable, "-m", "kshot_paper.train", "-l", "ERROR"]
    full = tmp_path / "full"
    subprocess.run([*py, "-F", str(full), "with", *args], check=True, cwd=tmp_path, env=env,
                   capture_output=True)
    killed = tmp_path / "killed"
    proc = subprocess.Popen([*py, "-F", str(killed), "with", *args], cwd=tmp_path, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    ckpt = killed / "1" / "checkpoint.pt"
    deadline = time.time() + 120
    while time.time() < deadline:
        if ckpt.exists():
            it = torch.load(ckpt, weights_only=False)["trainer"]["iteration"]
            if it >= 2:
                break
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    it = torch.load(ckpt, weights_only=False)["trainer"]["iteration"]
    assert it < 30, "the run finished before it was killed; make it longer"
    resumed = tmp_path / "resumed"
    subprocess.run([*py, "-F", str(resumed), "with", *args, f"resume={killed / '1'}"],
                   check=True, cwd=tmp_path, env=env, capture_output=True)
    info = json.loads((resumed / "1" / "info.json").read_text())
    assert info["resumed_from"]["iteration"] == it
    assert _strip_timestamps(_metrics(resumed / "1")) == _strip_timestamps(_metrics(full / "1"))
    assert (resumed / "1" / "eval_trajectories.json").exists()


@pytest.mark.parametrize("target,direction", [(5.0, 1), (-5.0, -1)])
def test_tuned_temperature_moves_towards_the_target_entropy(target, direction):
    """With target_entropy set, α rises while the policy's entropy is below the target and
    falls while above; without it α stays the configured constant."""
    cfg = ex.run(named_configs=["nav2d", "smoke"], config_updates={
        **QUIET, "target_entropy": target, "n_iterations": 1}, options={"--loglevel": "ERROR"}
    ).config
    tr = KShotTrainer(dict(cfg))
    for _ in range(3):
        tr.iterate()
    assert (tr.alpha - cfg["alpha_temp"]) * direction > 0
    fixed = KShotTrainer({**cfg, "target_entropy": None})
    fixed.iterate()
    assert fixed.alpha == cfg["alpha_temp"]


def _smoke_cfg(bench="nav2d", **updates):
    return dict(ex.run(named_configs=[bench, "smoke"], config_updates={
        **QUIET, "n_iterations": 1, **updates}, options={"--loglevel": "ERROR"}).config)


@pytest.mark.parametrize("adaptation", ["reparam", "score", "none"])
def test_replay_meta_update_split_equals_masked_path(adaptation):
    """Cutting the trial and test parts out of complete sequences gives the masked update."""
    cfg = _smoke_cfg(adaptation=adaptation)
    tr = KShotTrainer(cfg)
    tr.iterate()  # fills D with complete nav2d sequences (nav2d never terminates)
    batch, ctx_all = tr.replay_batch()
    assert tr._trial_length(batch) == cfg["trials"] * cfg["horizon"]
    start = copy.deepcopy(tr.state_dict())  # state_dict() holds the live tensors
    after = {}
    for split in (True, False):
        tr.load_state_dict(copy.deepcopy(start))
        out = tr.replay_meta_update(batch, ctx_all.detach(), split=split)
        # compare the (clipped) gradients: Adam's first step is ±lr for any gradient, so the
        # parameters would amplify rounding in gradient entries near zero
        after[split] = ({k: v.grad.clone() for k, v in tr.policy.named_parameters()}, out)
    (g_split, o_split), (g_mask, o_mask) = after[True], after[False]
    assert o_split["loss/meta_replay"] == pytest.approx(o_mask["loss/meta_replay"], rel=1e-5)
    assert max(float(g.abs().max()) for g in g_mask.values()) > 0
    for k in g_mask:
        torch.testing.assert_close(g_split[k], g_mask[k], rtol=1e-4, atol=1e-6)


def test_replay_meta_update_masks_when_a_sequence_ended_early():
    """An Ant sequence cut short by a termination is not split at K·H."""
    tr = KShotTrainer(_smoke_cfg())
    tr.iterate()
    batch, _ = tr.replay_batch()
    short = {**batch, "mask": batch["mask"].clone()}
    short["mask"][0, -5:] = False
    assert tr._trial_length(short) is None
    moved = {**batch, "is_test": torch.roll(batch["is_test"], 1, dims=1)}
    assert tr._trial_length(moved) is None


def test_twin_q_critic_loss_is_eq9_for_each_head_and_trains_both():
    from kshot_paper import objectives
    from kshot_paper.replay import bootstrap_inputs

    tr = KShotTrainer(_smoke_cfg(twin_q=True, target_encoder=False))
    tr.iterate()
    batch, ctx_all = tr.replay_batch()
    c_t, c_next = ctx_all[:, :-1].detach(), ctx_all[:, 1:].detach()
    boot, not_done = bootstrap_inputs(batch, tr.cfg["bootstrap_across_episodes"],
                                      tr.cfg["finite_horizon"])
    with torch.no_grad():
        v_next = tr.v_target(boot, c_next)
        expected = sum(float(objectives.q_loss(q, tr.cfg["reward_scale"] * batch["rew"], v_next,
                                               tr.cfg["gamma"], not_done, mask=batch["mask"]))
                       for q in tr.q_net.heads(batch["obs"], batch["act"], c_t))
    before = copy.deepcopy(tr.q_net.state_dict())
    out = tr.critic_update(batch, ctx_all)
    assert out["loss/q"] == pytest.approx(expected, rel=1e-5)
    for head in ("q1", "q2"):
        key = f"{head}.body.0.weight"
        assert not torch.equal(tr.q_net.state_dict()[key], before[key])


def test_flags_must_be_booleans():
    with pytest.raises(ConfigError, match="twin_q='yes'"):
        KShotTrainer({**_smoke_cfg(), "twin_q": "yes"})


def test_finite_horizon_is_a_boolean_and_reaches_the_critic_target():
    with pytest.raises(ConfigError, match="finite_horizon=1"):
        KShotTrainer({**_smoke_cfg(), "finite_horizon": 1})
    losses = {}
    for flag in (False, True):
        tr = KShotTrainer(_smoke_cfg(finite_horizon=flag))
        tr.iterate()
        batch, ctx_all = tr.replay_batch()
        losses[flag] = tr.critic_update(batch, ctx_all)["loss/q"]
    assert losses[True] != losses[False]  # same seed, same data: only the last target moved


@pytest.mark.parametrize("across", [True, False])
def test_critic_check_returns_are_the_discounted_returns_actually_earned(across):
    """With α = 0 the soft return is the plain discounted return: within the test episode
    (the sequence's last) it is Phase.returns_to_go(γ); over a trial state it runs on through
    the later episodes of the task when the critic bootstraps across episodes."""
    cfg = _smoke_cfg(alpha_temp=0.0, reward_scale=3.0, bootstrap_across_episodes=across)
    tr = KShotTrainer(cfg)
    tasks = tr.sample_tasks(cfg["n_tasks"])
    trial, carry = tr.sample_trials(tr.envs, tasks)
    params = tr.adapt(trial)
    test = tr.run_adapted(tr.envs, params, carry)
    out = tr.critic_check(params, trial, test)
    gamma, scale = cfg["gamma"], cfg["reward_scale"]
    expected_test = scale * test.returns_to_go(gamma)
    assert out["critic/return_test"] == pytest.approx(float(expected_test.mean()), rel=1e-5)
    with torch.no_grad():
        q = tr.q_net(test.obs, test.act, test.context)
    assert out["critic/q_test"] == pytest.approx(float(q.mean()), rel=1e-5)
    if not across:
        assert "critic/return_trial" not in out
        return
    rew = scale * torch.cat([trial.rew, test.rew], 1).double()
    length = rew.shape[1]
    powers = gamma ** torch.arange(length, dtype=torch.float64)
    by_hand = torch.stack([(rew[:, t:] * powers[: length - t]).sum(1)
                           for t in range(trial.obs.shape[1])], 1)
    assert out["critic/return_trial"] == pytest.approx(float(by_hand.mean()), rel=1e-5)
    assert abs(out["critic/return_trial"] - out["critic/return_test"]) > 1e-6


def test_sequence_clock_runs_down_over_trials_and_test_and_reaches_every_network():
    cfg = _smoke_cfg(sequence_clock=True)
    tr = KShotTrainer(cfg)
    assert tr.policy.obs_dim == tr.envs[0].observation_space.shape[0] + 1
    tr.iterate()
    length = (cfg["trials"] + 1) * cfg["horizon"]
    clock = torch.from_numpy(tr.replay.obs[: cfg["n_tasks"], :length, -1])
    expected = (length - torch.arange(float(length))) / length
    for row in clock:
        torch.testing.assert_close(row, expected)


def test_target_encoder_gives_the_bootstrap_contexts_and_follows_by_delta():
    """With ``target_encoder`` V̂(s'|c') takes c' from the slow copy φ' (not φ), which then
    moves δ of the way to the updated φ; it is saved and restored with the run."""
    from kshot_paper import objectives
    from kshot_paper.replay import bootstrap_inputs

    tr = KShotTrainer(_smoke_cfg(target_encoder=True, delta=0.25))
    tr.iterate()
    with torch.no_grad():  # make φ' differ from φ, so the test can tell which one was used
        for p in tr.encoder_target.parameters():
            p.add_(0.3 * torch.randn_like(p))
    batch, ctx_all = tr.replay_batch()
    boot, not_done = bootstrap_inputs(batch, True, tr.cfg["finite_horizon"])
    with torch.no_grad():
        c_target = tr.encoder_target.sequence(batch["obs"], batch["act"], batch["rew"],
                                              batch["next_obs"], batch["lengths"])[:, 1:]
        assert not torch.allclose(c_target, ctx_all[:, 1:])
        v_next = tr.v_target(boot, c_target)
        expected = sum(float(objectives.q_loss(
            q, tr.cfg["reward_scale"] * batch["rew"], v_next, tr.cfg["gamma"], not_done,
            mask=batch["mask"])) for q in tr.q_net.heads(batch["obs"], batch["act"],
                                                         ctx_all[:, :-1]))
    old_target = copy.deepcopy(tr.encoder_target.state_dict())
    out = tr.critic_update(batch, ctx_all)
    assert out["loss/q"] == pytest.approx(expected, rel=1e-5)
    new, online = tr.encoder_target.state_dict(), tr.encoder.state_dict()
    for k in new:
        torch.testing.assert_close(new[k], 0.75 * old_target[k] + 0.25 * online[k])
    other = KShotTrainer(_smoke_cfg(target_encoder=True, delta=0.25))
    other.load_state_dict(copy.deepcopy(tr.state_dict()))
    for k, v in other.encoder_target.state_dict().items():
        torch.testing.assert_close(v, new[k])
