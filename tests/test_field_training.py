"""Sampling and training of the field on the synthetic moving-disc problem (real torch training)."""

import math

import numpy as np
import pytest
import torch

import field
from field import synthetic as syn
from field.sampling import segment_points, uniform_points

torch.set_num_threads(1)


def _trainer(activation="relu", seed=0, **cfg):
    model = field.CollisionField(activation=activation, bounds=syn.BOUNDS, t_range=syn.T_RANGE, seed=seed)
    return field.FieldTrainer(model, syn.label, field.TrainConfig(**cfg), seed=seed)


def test_config_rejects_unknown_and_bad_values():
    with pytest.raises(ValueError, match="unknown TrainConfig keys"):
        field.TrainConfig.from_dict({"lr": 0.1, "learning_rate": 0.1})
    assert field.TrainConfig.from_dict({"betas": [0.9, 0.99]}).betas == (0.9, 0.99)
    with pytest.raises(ValueError, match="lr"):
        field.TrainConfig(lr=0.0)
    with pytest.raises(ValueError, match="betas"):
        field.TrainConfig(betas=(0.9, 1.0))
    assert field.TrainConfig().lr == 0.1 and field.TrainConfig().betas == (0.9, 0.9)


def test_segment_points_interpolate_without_extrapolating():
    rng = np.random.default_rng(0)
    traj = np.array([[0.0, 0.0, 3.0, 0.0], [10.0, 5.0, -3.0, 2.0], [10.0, 15.0, -3.0, 4.0]])
    pts = segment_points(traj, rng)
    assert pts.shape == (2, 4)
    assert 0 <= pts[0, 0] <= 10 and 0 <= pts[0, 1] <= 5 and 0 <= pts[0, 3] <= 2
    assert pts[1, 0] == 10 and 5 <= pts[1, 1] <= 15
    # heading goes the short way round through pi, not through 0
    assert abs(pts[0, 2]) >= 3.0


def test_uniform_points_cover_bounds():
    pts = uniform_points(500, syn.BOUNDS, syn.T_RANGE, np.random.default_rng(1))
    assert pts.shape == (500, 4)
    assert pts[:, :2].min() >= 0 and pts[:, :2].max() <= 100 and pts[:, 3].max() <= 20


def test_batch_composition_and_determinism():
    traj = syn.trajectory(50)
    cfg = field.TrainConfig()
    a, b = _trainer(seed=3), _trainer(seed=3)
    first = a.sample(traj)
    np.testing.assert_array_equal(first, b.sample(traj))
    assert first.shape == (len(cfg.coarse_sigmas_xy) * 49 + cfg.n_uniform, 4)
    a.online_step(traj)  # the batch had colliding points, so the replay buffer is now used
    assert a.sample(traj).shape[0] == first.shape[0] + cfg.n_replay


def test_bad_label_fn_output_raises():
    model = field.CollisionField(bounds=syn.BOUNDS, t_range=syn.T_RANGE)
    trainer = field.FieldTrainer(model, lambda p: np.zeros(3, dtype=bool))
    with pytest.raises(ValueError, match="label_fn returned shape"):
        trainer.online_step(syn.trajectory(20))
    with pytest.raises(ValueError, match="traj_poses"):
        trainer.online_step(np.zeros((5, 3)))


def test_online_steps_reduce_the_loss():
    trainer = _trainer()
    traj = syn.trajectory()
    losses = [trainer.online_step(traj) for _ in range(300)]
    assert np.mean(losses[-30:]) < 0.6 * np.mean(losses[:30])
    assert trainer.steps == 300


def test_train_to_accuracy_then_refine_keeps_old_neighbourhood():
    trainer = _trainer()
    traj = syn.trajectory()
    report = trainer.train_to_accuracy(traj, target_accuracy=0.95, max_steps=1500, eval_every=25)
    assert report.reached and report.accuracy >= 0.95
    assert 0 <= report.fnr <= 1 and 0 <= report.fpr <= 1
    assert report.steps % 25 == 0 and report.seconds > 0
    # an honest re-measure on a fresh held-out draw agrees
    fresh = trainer.evaluate(traj, n=2000, seed=999)
    assert fresh["accuracy"] >= 0.93 and fresh["n_positive"] > 50

    moved = syn.trajectory(offset=8.0)
    refined = trainer.refine(moved, steps=150)
    assert refined.steps == 150 and refined.accuracy >= 0.93
    assert not math.isnan(refined.accuracy_previous) and refined.accuracy_previous >= 0.9


def test_unreachable_target_says_so():
    trainer = _trainer()
    report = trainer.train_to_accuracy(syn.trajectory(), target_accuracy=1.0, max_steps=20, eval_every=10)
    assert not report.reached and report.steps == 20
