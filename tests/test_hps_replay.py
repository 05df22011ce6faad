"""Replay backend of the body estimator (pure Python, no ROS)."""
import numpy as np
import pytest

from cha_core.body.smplx_layout import SmplxParams
from cha_core.hps import CAMERA_PINHOLE, CAMERA_WEAK_PERSPECTIVE, BodyEstimate, ReplayStore


def estimate(marker: float, **camera) -> BodyEstimate:
    params = SmplxParams()
    params.transl = np.array([marker, 0.0, 2.0], np.float32)
    return BodyEstimate(params=params, frame_id="camera", **camera)


def test_lookup_nearest_within_tolerance():
    store = ReplayStore()
    for stamp in (1_000, 2_000, 3_000):
        store.add(stamp, estimate(stamp / 1000))
    assert store.lookup(2_000).params.transl[0] == 2.0
    assert store.lookup(2_400, tolerance_ns=500).params.transl[0] == 2.0
    assert store.lookup(2_600, tolerance_ns=500).params.transl[0] == 3.0
    assert store.lookup(2_500, tolerance_ns=500).params.transl[0] == 2.0  # tie: the earlier
    assert store.lookup(2_400, tolerance_ns=300) is None
    assert store.lookup(10_000, tolerance_ns=1_000) is None
    assert ReplayStore().lookup(0, 10) is None
    with pytest.raises(ValueError, match="tolerance"):
        store.lookup(0, -1)


def test_store_is_bounded_and_evicts_oldest_stamp():
    store = ReplayStore(capacity=3)
    for stamp in (50, 10, 40, 20, 30):
        store.add(stamp, estimate(stamp))
    assert len(store) == 3
    assert store.lookup(10) is None and store.lookup(20) is None
    assert [store.lookup(s).params.transl[0] for s in (30, 40, 50)] == [30, 40, 50]
    store.add(40, estimate(41))  # same stamp replaces
    assert len(store) == 3 and store.lookup(40).params.transl[0] == 41


def test_invalid_estimates_rejected():
    store = ReplayStore()
    bad = estimate(1.0)
    bad.params.global_orient = np.array([np.nan, 0, 0], np.float32)
    with pytest.raises(ValueError, match="NaN"):
        store.add(0, bad)
    with pytest.raises(ValueError, match="weak_perspective is empty"):
        store.add(0, estimate(1.0, camera_model=CAMERA_WEAK_PERSPECTIVE))
    with pytest.raises(ValueError, match="intrinsics has shape"):
        store.add(0, estimate(1.0, camera_model=CAMERA_PINHOLE, intrinsics=np.eye(4)))
    with pytest.raises(ValueError, match="camera_model"):
        store.add(0, estimate(1.0, camera_model=7))
    with pytest.raises(ValueError, match="capacity"):
        ReplayStore(capacity=0)
    assert len(store) == 0
    store.add(0, estimate(1.0, camera_model=CAMERA_PINHOLE, intrinsics=np.eye(3)))
    assert store.lookup(0).intrinsics.shape == (3, 3)
