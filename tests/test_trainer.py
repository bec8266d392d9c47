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
    assert 0 < r.info["cpu_minutes"] < 5  # this process's CPU time, for cost tables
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
        params = tr.adapt(trial)
        theta = dict(tr.policy.named_parameters())
        diff = max(float((params[k] - v).detach().abs().max()) for k, v in theta.items())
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
    # (the logged values come as 0-d tensors, read once an iteration by iterate)
    assert float(o_split["loss/meta_replay"]) == pytest.approx(float(o_mask["loss/meta_replay"]),
                                                               rel=1e-5)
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
    short["host"] = {**batch["host"], "mask": short["mask"]}  # (what Python reads of it)
    assert tr._trial_length(short) is None
    moved = {**batch, "is_test": torch.roll(batch["is_test"], 1, dims=1)}
    moved["host"] = {**batch["host"], "is_test": moved["is_test"]}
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
    assert float(out["loss/q"]) == pytest.approx(expected, rel=1e-5)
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
        losses[flag] = float(tr.critic_update(batch, ctx_all)["loss/q"])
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
    assert float(out["loss/q"]) == pytest.approx(expected, rel=1e-5)
    new, online = tr.encoder_target.state_dict(), tr.encoder.state_dict()
    for k in new:
        torch.testing.assert_close(new[k], 0.75 * old_target[k] + 0.25 * online[k])
    other = KShotTrainer(_smoke_cfg(target_encoder=True, delta=0.25))
    other.load_state_dict(copy.deepcopy(tr.state_dict()))
    for k, v in other.encoder_target.state_dict().items():
        torch.testing.assert_close(v, new[k])


def test_max_env_steps_ends_the_run_at_the_first_iteration_past_the_budget():
    """The long preset's budget: the run stops once env_steps >= max_env_steps (a whole
    iteration is never cut), evaluates there, and the iteration count is only a cap."""
    r = run("cheetah_dir", "smoke", max_env_steps=300, n_iterations=50, eval_every=50)
    per_iter = r.config["n_tasks"] * (r.config["trials"] + 1) * r.config["horizon"]  # 120
    assert r.info["env_steps"] == 360 == 3 * per_iter
    assert r.result == r.info["final_eval"]["test/return"]
    capped = run("cheetah_dir", "smoke", max_env_steps=10**6, n_iterations=2)
    assert capped.info["env_steps"] == 2 * per_iter


@pytest.mark.parametrize("value", [0, -5, True, 2.5, "many"])
def test_max_env_steps_must_be_none_or_a_positive_integer(value):
    with pytest.raises(ConfigError) as err:
        run("cheetah_dir", "smoke", max_env_steps=value)
    assert "max_env_steps" in str(err.value) and repr(value) in str(err.value)


def test_long_preset_gives_every_mujoco_benchmark_the_same_env_step_budget():
    for bench in ("cheetah_dir", "cheetah_vel", "ant_dir"):
        cfg = ex.run("print_config", named_configs=[bench, "long"],
                     options={"--loglevel": "ERROR"}).config
        assert cfg["max_env_steps"] == 500_000 and cfg["trials"] == 2 and cfg["horizon"] == 200
        assert cfg["n_iterations"] * cfg["n_tasks"] * 3 * 200 > 500_000  # only a cap


def test_a_run_validates_its_config_once(monkeypatch):
    """run_training leaves the validation to KShotTrainer (one check, one place)."""
    import kshot_paper.train as train_module
    import kshot_paper.trainer_state as state_module

    calls = []
    original = state_module.validate_config

    def counting(cfg):
        calls.append(1)
        original(cfg)

    monkeypatch.setattr(state_module, "validate_config", counting)
    monkeypatch.setattr(train_module, "validate_config", counting, raising=False)
    run("nav2d", "smoke", n_iterations=1)
    assert len(calls) == 1


def _shorten(replay, lengths):
    """Let the first stored sequences end early, as Ant's terminations make them."""
    for k, n in enumerate(lengths):
        replay.lengths[k] = n
        for name in replay.FIELDS:
            getattr(replay, name)[k, n:] = 0


def test_critic_update_on_a_batch_cut_to_its_longest_sequence_is_the_masked_update():
    """Sequences that ended early: the batch is cut to its longest sequence and Q, V, V̂, π see
    the valid transitions only; losses and gradients equal eqs. (9)-(10) as masked means over
    the batch padded to the replay's full length, with the same ε."""
    from kshot_paper import objectives
    from kshot_paper.replay import bootstrap_inputs

    tr = KShotTrainer(_smoke_cfg(target_encoder=False, max_grad_norm=0.0, seed=2))
    tr.iterate()
    full = tr.replay.max_len
    _shorten(tr.replay, [50, 33, 61, 12])
    start = copy.deepcopy(tr.state_dict())
    batch, ctx_all = tr.replay_batch()
    cut = int(batch["lengths"].max())
    assert batch["obs"].shape[1] == batch["mask"].shape[1] == cut < full
    out = tr.critic_update(batch, ctx_all)
    params = [*tr.q_net.parameters(), *tr.v_net.parameters(), *tr.encoder.parameters()]
    got = [p.grad.clone() for p in params]

    tr.load_state_dict(copy.deepcopy(start))
    padded = {k: torch.cat([v, v.new_zeros(v.shape[0], full - cut, *v.shape[2:])], 1)
              if v.dim() >= 2 and v.shape[1] == cut else v for k, v in batch.items()
              if k != "host"}
    padded["task"] = batch["task"]
    tr.replay.sample(tr.cfg["batch_sequences"], tr.rngs.np)  # the same draw as replay_batch's
    cfg, mask = tr.cfg, padded["mask"]
    ctx = tr.encoder.sequence(padded["obs"], padded["act"], padded["rew"], padded["next_obs"],
                              padded["lengths"])
    boot, not_done = bootstrap_inputs(padded, cfg["bootstrap_across_episodes"],
                                      cfg["finite_horizon"])
    eps = torch.randn(*padded["act"].shape, generator=tr.rngs.torch)
    with torch.no_grad():
        v_next = tr.v_target(boot, ctx[:, 1:])
    loss_q = sum(objectives.q_loss(q, cfg["reward_scale"] * padded["rew"], v_next, cfg["gamma"],
                                   not_done, mask=mask)
                 for q in tr.q_net.heads(padded["obs"], padded["act"], ctx[:, :-1]))
    c_det = ctx[:, :-1].detach()
    with torch.no_grad():
        new_act, log_prob, _ = tr.policy(padded["obs"], c_det, eps)
        q_new = tr.q_net(padded["obs"], new_act, c_det)
    loss_v = objectives.value_loss(tr.v_net(padded["obs"], c_det), q_new, log_prob, tr.alpha,
                                   mask=mask)
    want = torch.autograd.grad(loss_q + loss_v, params, allow_unused=True)
    assert float(out["loss/q"]) == pytest.approx(float(loss_q.detach()), rel=1e-6)
    assert float(out["loss/v"]) == pytest.approx(float(loss_v.detach()), rel=1e-6)
    for g, w in zip(got, want, strict=True):
        torch.testing.assert_close(g, torch.zeros_like(g) if w is None else w,
                                   rtol=1e-5, atol=1e-7)


def test_trial_length_is_none_for_a_cut_batch_of_equal_lengths():
    """Every sequence ending at the same early step fills its cut batch, but the batch holds
    no test part at K·H: the replay meta-update must mask, not split."""
    tr = KShotTrainer(_smoke_cfg())
    tr.iterate()
    _shorten(tr.replay, [30] * len(tr.replay))
    batch, _ = tr.replay_batch()
    assert bool(batch["mask"].all()) and tr._trial_length(batch) is None


def test_device_key_cpu_given_explicitly_gives_the_default_run_bit_for_bit():
    """``device=cpu`` (and ``auto`` on a machine without CUDA) runs the same code as the
    default: identical metrics every iteration and identical final parameters, on Ant's
    sequences of mixed lengths."""
    runs = []
    devices = [None, "cpu"] + ([] if torch.cuda.is_available() else ["auto"])
    for device in devices:
        cfg = _smoke_cfg("ant_dir", n_iterations=3, horizon=40)
        if device is not None:
            cfg["device"] = device
        tr = KShotTrainer(cfg)
        assert tr.device == torch.device("cpu")
        metrics = [tr.iterate() for _ in range(3)] + [tr.evaluate()[0]]
        runs.append((metrics, [p.detach().clone() for p in tr.policy.parameters()]))
    assert not bool(torch.from_numpy(tr.replay.lengths[:len(tr.replay)] == 120).all())
    for metrics, params in runs[1:]:
        assert metrics == runs[0][0]
        assert all(torch.equal(a, b) for a, b in zip(params, runs[0][1], strict=True))


def test_device_key_is_validated_and_cuda_without_a_gpu_is_a_clear_error():
    from kshot_paper.trainer_state import resolve_device

    with pytest.raises(ConfigError, match="device='tpu'"):
        KShotTrainer(_smoke_cfg(device="tpu"))
    if torch.cuda.is_available():
        assert resolve_device("auto") == torch.device("cuda")
    else:
        assert resolve_device("auto") == torch.device("cpu")
        with pytest.raises(ConfigError, match="device='cuda'.*no CUDA device"):
            KShotTrainer(_smoke_cfg(device="cuda"))


def test_networks_and_optimizers_live_on_the_device_with_fused_adam():
    tr = KShotTrainer(_smoke_cfg(device="cpu"))
    for net in (tr.encoder, tr.encoder_target, tr.policy, tr.q_net, tr.v_net, tr.v_target):
        assert all(t.device == tr.device for t in (*net.parameters(), *net.buffers()))
    assert tr.log_alpha.device == tr.device
    for opt in (tr.policy_opt, tr.critic_opt, tr.encoder_opt, tr.alpha_opt):
        assert all(group["fused"] for group in opt.param_groups)


def test_a_checkpoint_resumes_under_another_device_setting(tmp_path, monkeypatch):
    """``device`` may differ between a run and its resume (the checkpoint is loaded onto the CPU
    and copied to the device); the resumed run ends as the uninterrupted one."""
    full = run("nav2d", "smoke", seed=7, n_iterations=2)
    original = KShotTrainer.iterate

    def dies_after_one(self):
        if self.iteration == 1:
            raise RuntimeError("killed")
        return original(self)

    monkeypatch.setattr(KShotTrainer, "iterate", dies_after_one)
    with pytest.raises(RuntimeError, match="killed"):
        run("nav2d", "smoke", seed=7, n_iterations=2, checkpoint_dir=str(tmp_path))
    monkeypatch.undo()
    config = torch.load(tmp_path / "checkpoint.pt", weights_only=False)["config"]
    load_checkpoint(tmp_path, {**config, "device": "auto"})  # no CheckpointError
    resumed = run("nav2d", "smoke", seed=7, n_iterations=2, device="auto",
                  resume=str(tmp_path))
    assert resumed.info["resumed_from"]["iteration"] == 1
    assert resumed.info["final_eval"] == full.info["final_eval"]


@pytest.mark.parametrize("named,updates", [
    (("oracle",), {}), ((), {"adaptation": "none"}), ((), {}), ((), {"critic_layer_norm": True}),
])
def test_transition_batches_train_every_method_through_the_same_loop(named, updates):
    """``batch_transitions`` on Ant (sequences of unequal length): each method completes."""
    r = run("ant_dir", "smoke", *named, batch_transitions=16, replay_meta_updates=1, **updates)
    assert r.status == "COMPLETED" and r.result == r.info["final_eval"]["test/return"]


def test_oracle_transition_batch_is_eq9_on_independent_transitions_with_the_task_as_context():
    from kshot_paper import objectives

    tr = KShotTrainer(_smoke_cfg("ant_dir", method="oracle", adaptation="none",
                                 batch_transitions=40, twin_q=True, target_encoder=False))
    tr.iterate()
    step, batch, ctx_all = tr.transition_batch()
    assert batch is None and ctx_all is None
    assert step.obs.shape == (40, tr.obs_dim) and step.c_t.shape == (40, tr.task_dim)
    stored = {tuple(f) for f in tr.replay.task[:len(tr.replay)]}
    assert {tuple(c.tolist()) for c in step.c_t} <= stored
    torch.testing.assert_close(step.c_t, step.c_next)
    with torch.no_grad():
        v_next = tr.v_target(step.boot_obs, step.c_next)
        expected = sum(float(objectives.q_loss(q, tr.cfg["reward_scale"] * step.rew, v_next,
                                               tr.cfg["gamma"], step.not_done))
                       for q in tr.q_net.heads(step.obs, step.act, step.c_t))
    out = tr.critic_step(step, torch.zeros(40, tr.act_dim))
    assert float(out["loss/q"]) == pytest.approx(expected, rel=1e-5)


def test_lstm_transition_batch_draws_valid_slots_and_trains_the_encoder_through_them():
    tr = KShotTrainer(_smoke_cfg("ant_dir", batch_transitions=30))
    tr.iterate()
    step, batch, ctx_all = tr.transition_batch()
    valid_ctx = ctx_all[:, :-1][batch["mask"]].detach()
    for c in step.c_t.detach():  # every drawn context is one of a valid slot
        assert torch.isclose(valid_ctx, c).all(1).any()
    before = copy.deepcopy(tr.encoder.state_dict())
    tr.critic_step(step, torch.zeros(30, tr.act_dim))
    assert any(not torch.equal(v, tr.encoder.state_dict()[k]) for k, v in before.items())


def test_transition_policy_step_ascends_the_soft_value_of_eq6_and_leaves_the_critic():
    tr = KShotTrainer(_smoke_cfg("cheetah_dir", method="oracle", adaptation="none",
                                 batch_transitions=25, max_grad_norm=0.0))
    tr.iterate()
    step, _, _ = tr.transition_batch()
    g_state = tr.rngs.torch.get_state()
    eps = torch.randn(25, tr.act_dim, generator=tr.rngs.torch)
    tr.rngs.torch.set_state(g_state)
    with torch.no_grad():
        a, log_prob, _ = tr.policy(step.obs, step.c_t, eps)
        expected = float((tr.q_net(step.obs, a, step.c_t) - tr.alpha * log_prob).mean())
    q_before = copy.deepcopy(tr.q_net.state_dict())
    theta = {k: v.detach().clone() for k, v in tr.policy.named_parameters()}
    out = tr.transition_policy_update(step.obs, step.c_t)
    assert -float(out["loss/meta_replay"]) == pytest.approx(expected, rel=1e-5)
    assert all(torch.equal(v, tr.q_net.state_dict()[k]) for k, v in q_before.items())
    assert any(not torch.equal(v, theta[k]) for k, v in tr.policy.named_parameters())


def test_critic_layer_norm_normalises_each_hidden_layer_of_q_and_v_only():
    tr = KShotTrainer(_smoke_cfg("cheetah_dir", critic_layer_norm=True))
    for net in (tr.q_net, tr.v_net, tr.v_target):
        norms = [m for m in net.modules() if isinstance(m, torch.nn.LayerNorm)]
        assert len(norms) == len(tr.cfg["hidden"]) * (2 if net is tr.q_net and
                                                      tr.cfg["twin_q"] else 1)
    assert not [m for m in tr.policy.modules() if isinstance(m, torch.nn.LayerNorm)]
    body = tr.v_net.body
    x = torch.randn(64, body[0].in_features) * 5 + 3
    h = body[1](body[0](x))  # Linear then LayerNorm: each row has mean 0, variance 1
    torch.testing.assert_close(h.mean(-1), torch.zeros(64), atol=1e-5, rtol=0)
    torch.testing.assert_close(h.var(-1, unbiased=False), torch.ones(64), atol=1e-3, rtol=0)


def test_droq_style_critics_drop_units_in_every_update_and_train():
    """critic_dropout puts Dropout before each LayerNorm of Q and V (DroQ's order); in the
    updates they are in training mode, so two evaluations of Q on one batch differ."""
    tr = KShotTrainer(_smoke_cfg("cheetah_dir", critic_layer_norm=True, critic_dropout=0.1))
    for net in (tr.q_net, tr.v_net):
        kinds = [type(m).__name__ for m in net.modules()
                 if isinstance(m, torch.nn.Dropout | torch.nn.LayerNorm)]
        assert kinds[:2] == ["Dropout", "LayerNorm"] and len(kinds) % 2 == 0
    x = torch.randn(32, tr.obs_dim), torch.randn(32, tr.act_dim), torch.randn(32, tr.task_dim
                                                                             if tr.oracle else
                                                                             tr.cfg["context_dim"])
    assert not torch.equal(tr.q_net(*x), tr.q_net(*x))
    r = run("cheetah_dir", "smoke", critic_layer_norm=True, critic_dropout=0.01,
            batch_transitions=16)
    assert r.status == "COMPLETED"


def test_encoder_every_shares_one_encoding_between_critic_steps_and_moves_phi_once():
    """With encoder_every=3 the LSTM encodes on critic steps 1 and 4 of an iteration only: the
    steps between draw from the same sequences with detached contexts, and φ moves only on the
    steps that encoded."""
    tr = KShotTrainer(_smoke_cfg("cheetah_dir", batch_transitions=20, encoder_every=3,
                                 critic_updates=4, replay_meta_updates=0))
    tr.iterate()
    calls, moved = [], []
    original = tr.encoder.sequence

    def counting(*a, **k):
        calls.append(1)
        return original(*a, **k)

    tr.encoder.sequence = counting
    tr._encoded = None
    for u in range(4):
        before = copy.deepcopy(tr.encoder.state_dict())
        step, batch, _ = tr.transition_batch(reuse=u % 3 > 0)
        assert step.c_t.requires_grad == (u % 3 == 0)
        tr.critic_step(step, torch.zeros(20, tr.act_dim))
        moved.append(any(not torch.equal(v, tr.encoder.state_dict()[k])
                         for k, v in before.items()))
    assert len(calls) == 2 and moved == [True, False, False, True]


def test_deferred_finiteness_checks_raise_at_the_flush_what_the_first_failing_check_would():
    """FiniteChecks records flags without reading them; the flush reads them all and raises
    the message check_finite / check_finite_parameters would have raised on the spot, for the
    first failing check in the order they were made; after a flush nothing is pending."""
    from kshot_paper.trainer_state import FiniteChecks, check_finite, check_finite_parameters

    net = torch.nn.Linear(2, 2)
    checks = FiniteChecks()
    checks.values("step 1", loss_q=torch.tensor(1.0), loss_v=torch.tensor(2.0))
    checks.parameters("step 1", net=net)
    checks.flush()  # all finite: nothing raised, nothing left
    checks.flush()
    with torch.no_grad():
        net.bias[1] = float("inf")
    checks.values("step 2", loss_q=torch.tensor(1.0), loss_v=torch.tensor(float("nan")))
    checks.parameters("step 2", net=net)
    checks.values("step 3", loss_q=torch.tensor(float("nan")))
    with pytest.raises(NonFiniteError) as deferred:
        checks.flush()
    with pytest.raises(NonFiniteError) as on_the_spot:
        check_finite("step 2", loss_q=torch.tensor(1.0), loss_v=torch.tensor(float("nan")))
    assert str(deferred.value) == str(on_the_spot.value) == "non-finite loss_v in step 2"
    checks.flush()  # the failed flush left nothing pending
    checks.parameters("step 4", net=net, log_alpha=torch.tensor(0.0))
    with pytest.raises(NonFiniteError) as deferred:
        checks.flush()
    with pytest.raises(NonFiniteError) as on_the_spot:
        check_finite_parameters("step 4", net=net, log_alpha=torch.tensor(0.0))
    assert str(deferred.value) == str(on_the_spot.value)
    assert str(deferred.value) == "non-finite parameter net.bias after step 4"


def test_acting_with_host_copies_of_the_networks_runs_the_same_iterations_bit_for_bit():
    """The path a GPU run takes (π and φ copied to the host each iteration, θ'_i copied there
    for the test episode), taken on the CPU with separate copies: the same metrics and
    parameters as acting with the modules themselves, and the copies follow θ and φ."""
    runs = []
    for copies in (False, True):
        tr = KShotTrainer(_smoke_cfg("ant_dir", n_iterations=3))
        if copies:
            tr.use_host_copies()
            with torch.no_grad():  # stale copies: the refresh must bring θ and φ over
                for p in (*tr.host_policy.parameters(), *tr.host_encoder.parameters()):
                    p.zero_()
        runs.append(([tr.iterate() for _ in range(3)], tr.state_dict()))
        if copies:
            tr.refresh_host_copies()
            for host, module in ((tr.host_policy, tr.policy), (tr.host_encoder, tr.encoder)):
                for h, p in zip(host.parameters(), module.parameters(), strict=True):
                    assert torch.equal(h, p)
    (metrics, state), (metrics_copies, state_copies) = runs
    assert metrics == metrics_copies
    for name in ("policy", "q_net", "v_net", "encoder"):
        for k, v in state[name].items():
            assert torch.equal(v, state_copies[name][k]), (name, k)
