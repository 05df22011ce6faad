"""Shape from keyframes (cha_core.hps.shape) and the silhouette pose refinement (cha_core.hps.refine)
on rendered masks of a known body: no MediaPipe, exact landmarks."""
import os

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

os.environ.setdefault("ANNY_CACHE_DIR", os.path.join(os.path.dirname(__file__), "..", ".cache", "anny"))

from cha_core.body.smplx_adapter import smplx_joint_positions  # noqa: E402
from cha_core.body.smplx_layout import SMPLX_BODY_JOINTS, SmplxParams  # noqa: E402
from cha_core.hps.fitting import LANDMARK_INDEX  # noqa: E402
from cha_core.hps.shape import LIMB_JOINTS, ShapeConfig, ShapeEstimator, ShapeKeyframe, scale_avatar  # noqa: E402

K = np.array([[420.0, 0.0, 127.5], [0.0, 420.0, 127.5], [0.0, 0.0, 1.0]])
TRUE_PHENOTYPE = {"gender": 0.2, "age": 0.8, "muscle": 0.6, "weight": 0.25, "height": 0.8, "proportions": 0.5}


@pytest.fixture(scope="module")
def anny():
    from cha_core.body.anny_backend import AnnyBody

    return AnnyBody()


@pytest.fixture(scope="module")
def renderer():
    from cha_core.render import Renderer

    with Renderer() as renderer:
        yield renderer


def camera_params(yaw: float, body_pose: np.ndarray | None = None) -> SmplxParams:
    """An upright body turned by yaw, 3 m in front of an OpenCV camera (y down, z forward)."""
    from cha_core.data.subjects import a_pose_params

    params = a_pose_params()
    orient = Rotation.from_rotvec([np.pi, 0.0, 0.0]) * Rotation.from_rotvec([0.0, yaw, 0.0])
    params.global_orient = orient.as_rotvec().astype(np.float32)
    if body_pose is not None:
        params.body_pose = body_pose.astype(np.float32)
    params.transl = np.array([0.0, 0.1, 3.0], np.float32)
    return params


def observe(avatar, params: SmplxParams, renderer):
    """(mask (256, 256) bool, MediaPipe-layout pixels (33, 2), world (33, 3), visibility (33,)) of a posed body."""
    from cha_core.drive.poser import AvatarPoser
    from cha_core.render import PINHOLE, Camera, Mesh

    body, _ = AvatarPoser(avatar).pose(params)
    camera = Camera(256, 256, np.eye(3), np.zeros(3), PINHOLE, intrinsics=K)
    mask = renderer.render([Mesh(body, avatar.body.faces)], camera, channels=("labels",)).mask
    tensor = lambda value: torch.as_tensor(np.asarray(value, np.float64))[None]
    joints = smplx_joint_positions(avatar.skeleton, tensor(params.global_orient), tensor(params.body_pose),
                                   transl=tensor(params.transl))[0].numpy()
    pixels, world, visibility = np.zeros((33, 2)), np.zeros((33, 3)), np.zeros(33)
    for name in LIMB_JOINTS:
        point = joints[SMPLX_BODY_JOINTS.index(name)]
        pixels[LANDMARK_INDEX[name]] = (K @ point)[:2] / point[2]
        world[LANDMARK_INDEX[name]] = point - joints[0]
        visibility[LANDMARK_INDEX[name]] = 1.0
    return mask, pixels, world, visibility


def test_shape_from_four_views_comes_close_to_the_true_body(anny, renderer):
    from cha_core.avatar.body_avatar import make_body_avatar

    truth = make_body_avatar(TRUE_PHENOTYPE, "truth", anny)
    keyframes = []
    for yaw in (0.0, 0.5 * np.pi, np.pi, 1.5 * np.pi):
        params = camera_params(yaw)
        mask, pixels, world, visibility = observe(truth, params, renderer)
        start = SmplxParams(global_orient=params.global_orient, body_pose=params.body_pose,
                            transl=np.array([0.05, 0.0, 3.2], np.float32))
        keyframes.append(ShapeKeyframe(start, pixels, world, visibility, mask, K))
    estimate = ShapeEstimator(anny, ShapeConfig(vertex_samples=1500)).estimate(keyframes)
    got = scale_avatar(make_body_avatar(estimate.phenotype, "estimate", anny), estimate.scale).body.vertices
    mean = make_body_avatar(None, "mean", anny).body.vertices
    error = lambda vertices: 1000.0 * np.linalg.norm(vertices - truth.body.vertices, axis=1).mean()
    assert error(mean) > 40.0
    assert error(got) < 0.4 * error(mean)
    assert estimate.inside_px.mean() < 1.5 and estimate.coverage_px.mean() < 5.0
    assert abs(estimate.phenotype["height"] - TRUE_PHENOTYPE["height"]) < 0.15
    with pytest.raises(ValueError, match="at least one keyframe"):
        ShapeEstimator(anny).estimate([])


def test_silhouette_refinement_moves_a_wrong_arm_onto_the_mask(anny, renderer):
    from cha_core.avatar.body_avatar import make_body_avatar
    from cha_core.hps.fitting import FIT_LANDMARKS, FitResult, KeypointFitter, keypoint_model_from_avatar
    from cha_core.hps.refine import SilhouetteRefiner
    from cha_core.metrics.masks import mask_iou

    avatar = make_body_avatar(None, "refine", anny)
    keypoint_model, tpose = keypoint_model_from_avatar(avatar)
    true = camera_params(0.3)
    wrong_pose = true.body_pose.copy()
    wrong_pose[SMPLX_BODY_JOINTS.index("left_shoulder") - 1, 2] += 0.45  # the arm raised 26 degrees
    wrong = camera_params(0.3, wrong_pose)
    mask, _, _, _ = observe(avatar, true, renderer)
    fitter = KeypointFitter(keypoint_model)
    wrong_points = fitter.points(wrong.global_orient, wrong.body_pose, np.zeros(3))
    true_points = fitter.points(true.global_orient, true.body_pose, true.transl)
    pixels = true_points @ K.T
    pixels = pixels[:, :2] / pixels[:, 2:]
    # The 3D landmarks carry the wrong arm; the image (2D landmarks, mask) the true one.
    fit = FitResult(wrong.global_orient.astype(np.float64), wrong.body_pose.astype(np.float64), np.zeros(3),
                    np.zeros((22, 3)), 1.0, 0.0, 0, wrong_points)
    refiner = SilhouetteRefiner(avatar, keypoint_model, tpose)
    refined = refiner.refine(fit, true.transl.astype(np.float64), wrong_points, np.ones(len(FIT_LANDMARKS)), pixels,
                             mask, K)
    assert refined.inside_px[1] < 0.5 * refined.inside_px[0]
    result = SmplxParams(global_orient=refined.global_orient, body_pose=refined.body_pose, transl=refined.transl)
    iou = lambda params: mask_iou(observe(avatar, params, renderer)[0], mask)
    assert iou(result) > iou(wrong) + 0.015
    shoulder = SMPLX_BODY_JOINTS.index("left_shoulder") - 1
    assert abs(refined.body_pose[shoulder, 2] - true.body_pose[shoulder, 2]) < 0.75 * 0.45
