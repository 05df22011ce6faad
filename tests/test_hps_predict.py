"""Body parameters predicted between detections (cha_core.hps.predict): constant-velocity motion is
continued exactly, the horizon and the gap bound it, predictions say they observed nothing."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cha_core.body.smplx_layout import SmplxParams
from cha_core.hps import BodyEstimate
from cha_core.hps.predict import BodyPredictor, PredictionConfig


def estimate(time_s: float) -> BodyEstimate:
    """A body turning at 1 rad/s about y, its left knee bending at 2 rad/s, walking 0.5 m/s along x."""
    params = SmplxParams(transl=np.array([0.5 * time_s, 0.0, 2.0], np.float32))
    params.global_orient[:] = (0.0, 1.0 * time_s, 0.0)
    params.body_pose[3] = (2.0 * time_s, 0.0, 0.0)
    params.betas[:] = 0.3
    return BodyEstimate(params=params, frame_id="camera")


def test_constant_velocity_motion_is_continued_exactly():
    predictor = BodyPredictor()
    assert predictor.predict(0.0) is None  # nothing detected yet
    predictor.add(0.0, estimate(0.0))
    held = predictor.predict(0.02)
    np.testing.assert_allclose(held.params.transl, estimate(0.0).params.transl)  # one detection: it holds
    predictor.add(1 / 15, estimate(1 / 15))
    predicted = predictor.predict(1 / 15 + 1 / 30).params
    truth = estimate(1 / 15 + 1 / 30).params
    np.testing.assert_allclose(predicted.transl, truth.transl, atol=1e-6)
    np.testing.assert_allclose(predicted.global_orient, truth.global_orient, atol=1e-5)
    np.testing.assert_allclose(predicted.body_pose, truth.body_pose, atol=1e-5)
    np.testing.assert_allclose(predicted.betas, truth.betas)
    assert predicted.confidence == 0.0 and not predicted.joint_confidence.any()
    assert predictor.predict(0.0).params.confidence == 0.0  # a stamp before the last detection: no step back


def test_a_rotation_across_pi_is_continued_the_short_way():
    predictor = BodyPredictor()
    for time_s, angle in ((0.0, np.pi - 0.05), (0.1, -np.pi + 0.05)):  # 0.1 rad past pi, wrapped
        detected = estimate(time_s)
        detected.params.global_orient[:] = (0.0, angle, 0.0)
        predictor.add(time_s, detected)
    rotation = Rotation.from_rotvec(predictor.predict(0.15).params.global_orient)
    expected = Rotation.from_rotvec([0.0, np.pi + 0.1, 0.0])
    assert (rotation.inv() * expected).magnitude() < 1e-5


def test_the_horizon_and_the_gap_bound_the_extrapolation():
    predictor = BodyPredictor(PredictionConfig(max_horizon_s=0.05, max_gap_s=0.2))
    predictor.add(0.0, estimate(0.0))
    predictor.add(0.1, estimate(0.1))
    far = predictor.predict(5.0).params
    np.testing.assert_allclose(far.transl, estimate(0.15).params.transl, atol=1e-6)  # stops 50 ms ahead
    assert not predictor.add(0.05, estimate(0.05))  # older than the last detection: ignored
    predictor.add(0.5, estimate(0.5))  # 0.4 s after the one before: too far apart for a velocity
    np.testing.assert_allclose(predictor.predict(0.53).params.transl, estimate(0.5).params.transl)
    predictor.reset()
    assert predictor.predict(0.6) is None


@pytest.mark.parametrize("settings", [dict(max_horizon_s=0.0), dict(max_gap_s=float("nan"))])
def test_bad_prediction_settings_are_rejected(settings):
    with pytest.raises(ValueError, match="must be finite and > 0"):
        PredictionConfig(**settings)


def test_non_finite_stamps_are_rejected():
    predictor = BodyPredictor()
    with pytest.raises(ValueError, match="finite"):
        predictor.add(float("nan"), estimate(0.0))
    with pytest.raises(ValueError, match="finite"):
        predictor.predict(float("inf"))
