"""Cameras in the HPS convention: pinhole (OpenCV) and weak-perspective (orthographic).

Both models first map world points (y up) into the camera frame, OpenCV axes
(x right, y down, z forward): ``X_c = R X_w + t``. Then

* pinhole: ``u = fx x/z + skew y/z + cx``, ``v = fy y/z + cy`` (pixels);
* weak perspective (cha_msgs/BodyParams ``weak_perspective = [s, tx, ty]``):
  normalised image coordinates ``(s (x + tx), s (y + ty))`` in [-1, 1] (x right,
  y down) and pixels ``u = (xn + 1) W/2 - 1/2``, ``v = (yn + 1) H/2 - 1/2`` (xn spans the
  width and yn the height; HPS crops are square, so one s fits both).

Pixel coordinates follow OpenCV: pixel (i, j) has its centre at u = i, v = j, so
row j of every rendered image is image row v = j. Depth is the camera-frame z.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

PINHOLE = "pinhole"
WEAK_PERSPECTIVE = "weak_perspective"


@dataclass(frozen=True, eq=False)
class Camera:
    """A camera with its image size, world-to-camera pose and projection model.

    Shapes: rotation (3, 3) world-to-camera, translation (3,) metres; intrinsics (3, 3)
    pixels (pinhole only); weak_perspective (3,) = [s per metre, tx m, ty m] (weak
    perspective only). near/far (metres, camera z) bound what is drawn.
    """

    width: int
    height: int
    rotation: np.ndarray
    translation: np.ndarray
    model: str = PINHOLE
    intrinsics: np.ndarray | None = None
    weak_perspective: np.ndarray | None = None
    near: float = 0.05
    far: float = 100.0

    def __post_init__(self) -> None:
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"image size must be positive, got {self.width}x{self.height}")
        rotation = np.asarray(self.rotation, dtype=np.float64)
        if rotation.shape != (3, 3) or not np.allclose(rotation @ rotation.T, np.eye(3), atol=1e-5) \
                or np.linalg.det(rotation) < 0:
            raise ValueError("rotation must be a (3, 3) proper rotation matrix")
        if np.shape(self.translation) != (3,):
            raise ValueError(f"translation must be (3,), got {np.shape(self.translation)}")
        if self.model == PINHOLE:
            if self.intrinsics is None or np.shape(self.intrinsics) != (3, 3):
                raise ValueError("a pinhole camera needs (3, 3) intrinsics")
            if self.intrinsics[0][0] <= 0 or self.intrinsics[1][1] <= 0:
                raise ValueError("focal lengths fx, fy must be positive")
        elif self.model == WEAK_PERSPECTIVE:
            if self.weak_perspective is None or np.shape(self.weak_perspective) != (3,):
                raise ValueError("a weak-perspective camera needs [s, tx, ty]")
            if self.weak_perspective[0] <= 0:
                raise ValueError("weak-perspective scale s must be positive")
        else:
            raise ValueError(f"model must be {PINHOLE!r} or {WEAK_PERSPECTIVE!r}, got {self.model!r}")
        if not 0 < self.near < self.far:
            raise ValueError(f"need 0 < near < far, got near={self.near}, far={self.far}")

    def to_camera(self, points: np.ndarray) -> np.ndarray:
        """World points (N, 3) -> camera-frame points (N, 3), float64."""
        points = np.asarray(points, dtype=np.float64)
        if points.ndim != 2 or points.shape[1] != 3:
            raise ValueError(f"points must be (N, 3), got {points.shape}")
        return points @ np.asarray(self.rotation, np.float64).T + np.asarray(self.translation, np.float64)

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World points (N, 3) -> (pixels (N, 2) as (u, v), depth (N,) camera z), float64.

        Pinhole points at z <= 0 get NaN pixels.
        """
        camera_points = self.to_camera(points)
        depth = camera_points[:, 2]
        if self.model == PINHOLE:
            K = np.asarray(self.intrinsics, dtype=np.float64)
            safe_z = np.where(depth > 1e-12, depth, np.nan)
            homogeneous = camera_points @ K.T
            return homogeneous[:, :2] / safe_z[:, None], depth
        normalised = self.normalised_coordinates(points)
        size = np.array([self.width, self.height], dtype=np.float64)
        return (normalised + 1.0) * size / 2.0 - 0.5, depth

    def normalised_coordinates(self, points: np.ndarray) -> np.ndarray:
        """Weak perspective only: world points (N, 3) -> (s (x + tx), s (y + ty)) (N, 2)."""
        if self.model != WEAK_PERSPECTIVE:
            raise ValueError("normalised coordinates are defined for the weak-perspective model")
        scale, tx, ty = (float(v) for v in self.weak_perspective)
        camera_points = self.to_camera(points)
        return scale * (camera_points[:, :2] + np.array([tx, ty]))

    def projection_matrix(self) -> np.ndarray:
        """(4, 4) float64 matrix from camera-frame points to OpenGL clip space.

        NDC x = 2(u + 1/2)/W - 1 and NDC y = 2(v + 1/2)/H - 1, so framebuffer row j is image
        row v = j (the vertical flip reverses triangle winding: front faces are clockwise).
        """
        near, far = self.near, self.far
        matrix = np.zeros((4, 4))
        if self.model == PINHOLE:
            K = np.asarray(self.intrinsics, dtype=np.float64)
            matrix[0, 0] = 2.0 * K[0, 0] / self.width
            matrix[0, 1] = 2.0 * K[0, 1] / self.width
            matrix[0, 2] = 2.0 * (K[0, 2] + 0.5) / self.width - 1.0
            matrix[1, 1] = 2.0 * K[1, 1] / self.height
            matrix[1, 2] = 2.0 * (K[1, 2] + 0.5) / self.height - 1.0
            matrix[2, 2] = (far + near) / (far - near)
            matrix[2, 3] = -2.0 * far * near / (far - near)
            matrix[3, 2] = 1.0
        else:
            scale, tx, ty = (float(v) for v in self.weak_perspective)
            matrix[0, 0] = scale
            matrix[0, 3] = scale * tx
            matrix[1, 1] = scale
            matrix[1, 3] = scale * ty
            matrix[2, 2] = 2.0 / (far - near)
            matrix[2, 3] = -(far + near) / (far - near)
            matrix[3, 3] = 1.0
        return matrix

    @property
    def center(self) -> np.ndarray:
        """Camera centre in the world frame (3,)."""
        return -np.asarray(self.rotation, np.float64).T @ np.asarray(self.translation, np.float64)


def look_at(eye: np.ndarray, target: np.ndarray,
            up: np.ndarray = (0.0, 1.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    """World-to-camera (R (3, 3), t (3,)) of an OpenCV camera at eye looking at target.

    Image up follows the world ``up``; raises ValueError if the view direction is parallel to it.
    """
    eye, target, up = (np.asarray(v, dtype=np.float64) for v in (eye, target, up))
    forward = target - eye
    distance = np.linalg.norm(forward)
    if distance < 1e-9:
        raise ValueError("eye and target coincide")
    forward /= distance
    up_length = np.linalg.norm(up)
    if up_length < 1e-12:
        raise ValueError("up must be a non-zero vector")
    right = np.cross(forward, up / up_length)
    right_length = np.linalg.norm(right)
    if right_length < 1e-9:
        raise ValueError("view direction is parallel to the up vector")
    right /= right_length
    down = np.cross(forward, right)
    rotation = np.stack([right, down, forward])
    return rotation, -rotation @ eye


def orbit_camera(target: np.ndarray, yaw: float, distance: float, width: int = 512, height: int = 512,
                 elevation: float = 0.0, vertical_fov: float = np.deg2rad(40.0),
                 model: str = PINHOLE) -> Camera:
    """Camera on a circle around ``target`` (world y up), looking at it.

    yaw (rad) turns about +y: yaw 0 puts the camera on +z looking towards -z (the front of
    a body in the SMPL-X rest frame, which faces +z), yaw pi/2 on +x. elevation (rad)
    raises the camera above the target's height. vertical_fov (rad) sets fy = fx (square
    pixels, principal point at the image centre). ``model=WEAK_PERSPECTIVE`` returns the
    orthographic camera that matches the pinhole scale at the target: s = 2 fx / (W distance),
    tx = ty = 0.
    """
    if distance <= 0:
        raise ValueError(f"distance must be positive, got {distance}")
    if not 0 < vertical_fov < np.pi:
        raise ValueError(f"vertical_fov must lie in (0, pi), got {vertical_fov}")
    target = np.asarray(target, dtype=np.float64)
    direction = np.array([np.sin(yaw) * np.cos(elevation), np.sin(elevation), np.cos(yaw) * np.cos(elevation)])
    rotation, translation = look_at(target + distance * direction, target)
    focal = 0.5 * height / np.tan(0.5 * vertical_fov)
    near, far = max(0.05, 0.05 * distance), 20.0 * distance + 10.0
    if model == PINHOLE:
        intrinsics = np.array([[focal, 0.0, (width - 1) / 2.0], [0.0, focal, (height - 1) / 2.0], [0.0, 0.0, 1.0]])
        return Camera(width, height, rotation, translation, PINHOLE, intrinsics=intrinsics, near=near, far=far)
    if model == WEAK_PERSPECTIVE:
        if width != height:
            raise ValueError("the weak-perspective orbit camera needs a square image (one scale s)")
        scale = 2.0 * focal / (width * distance)
        # Orthographic: the target sits at camera z = distance; tx = ty = 0 centres it.
        return Camera(width, height, rotation, translation, WEAK_PERSPECTIVE,
                      weak_perspective=np.array([scale, 0.0, 0.0]), near=near, far=far)
    raise ValueError(f"model must be {PINHOLE!r} or {WEAK_PERSPECTIVE!r}, got {model!r}")
