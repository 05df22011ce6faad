"""Human pose and shape (HPS) estimation backends: body parameters for each camera frame."""
from cha_core.hps.replay import (CAMERA_NONE, CAMERA_PINHOLE, CAMERA_WEAK_PERSPECTIVE, BodyEstimate,
                                 ReplayStore)

__all__ = ["BodyEstimate", "CAMERA_NONE", "CAMERA_PINHOLE", "CAMERA_WEAK_PERSPECTIVE", "ReplayStore"]
