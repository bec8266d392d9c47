"""The step-size sweep on a trained checkpoint: paired with the trainer's own evaluation."""

import numpy as np
import pytest

from kshot_paper import step_sizes
from kshot_paper.train import ex


def _trained(tmp_path, **updates):
    r = ex.run(named_configs=["nav2d", "smoke"],
               config_updates={"progress": False, "n_iterations": 2, "checkpoint_every": 1,
                               **updates},
               options={"--loglevel": "ERROR", "--file_storage": str(tmp_path)})
    assert r.status == "COMPLETED"
    return tmp_path / "1"


def test_sweep_at_zero_and_the_trained_step_equals_the_trainers_evaluation(tmp_path):
    """From the same checkpoint (hence the same random streams), β = 0 gives the return the
    evaluation reports for the unadapted θ, and the trained β the one it reports for θ'."""
    run_dir = _trained(tmp_path, inner_lr=0.5)
    metrics, _ = step_sizes.load_trainer(run_dir).evaluate()
    result = step_sizes.sweep(step_sizes.load_trainer(run_dir), betas=(0.5, 0.0), rounds=1)
    assert result["betas"] == [0.0, 0.5] and result["trained_beta"] == 0.5
    at_zero, at_trained = np.mean(result["returns"][0], axis=1)
    assert at_zero == pytest.approx(metrics["test/return_unadapted"], abs=1e-9)
    assert at_trained == pytest.approx(metrics["test/return"], abs=1e-9)
    # the step moves θ on this checkpoint, so the pairing is not trivially equal
    assert at_zero != pytest.approx(at_trained, abs=1e-9)


def test_sweep_leaves_the_trained_step_size_and_draws_new_trials_each_round(tmp_path):
    trainer = step_sizes.load_trainer(_trained(tmp_path), n_eval_tasks=3)
    before = trainer.cfg["inner_lr"]
    result = step_sizes.sweep(trainer, betas=(0.0, 0.2), rounds=2)
    assert trainer.cfg["inner_lr"] == before
    r = np.asarray(result["returns"])
    assert r.shape == (2, 2, 3)
    assert not np.allclose(r[0], r[1]), "the second round repeated the first one's trials"
    rows = step_sizes.summary(result)
    assert rows[0]["gain"] == 0.0
    assert rows[1]["gain"] == pytest.approx(float((r[:, 1] - r[:, 0]).mean()))
    assert "| 0.2 |" in step_sizes.markdown(result)


def test_bad_step_sizes_and_runs_without_a_step_are_refused(tmp_path):
    with pytest.raises(ValueError, match=r"finite and ≥ 0, got \[-0.1\]"):
        step_sizes.check_betas([0.0, -0.1])
    with pytest.raises(ValueError, match="at least one"):
        step_sizes.check_betas([])
    with pytest.raises(ValueError, match="adaptation 'none'"):
        step_sizes.load_trainer(_trained(tmp_path, adaptation="none"))
