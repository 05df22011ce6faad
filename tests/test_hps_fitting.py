"""Keypoint fitting of the body model (cha_core.hps.fitting): mapping, kinematics, recovery, warm start."""

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation


from cha_core.body.smplx_layout import SMPLX_BODY_JOINTS  # noqa: E402
from cha_core.hps.fitting import (FIT_LANDMARKS, LANDMARK_INDEX, MEDIAPIPE_LANDMARKS, FitConfig,  # noqa: E402
                                  KeypointFitter, joint_attachments, keypoint_model_from_avatar,
                                  landmark_targets, landmarks_to_smplx, mpjpe_mm)
from cha_core.metrics.alignment import similarity_transform
from cha_core.selection.yaw import wrap_angle, yaw_from_global_orient  # noqa: E402

# Optical frame of a camera in front of a body that faces it: x right (the body's left), y down, z away.
FACING_CAMERA = Rotation.from_euler("x", np.pi)


@pytest.fixture(scope="module")
def body():
    from cha_core.avatar.body_avatar import make_body_avatar

    avatar = make_body_avatar(None, "test-hps")
    model, vertices = keypoint_model_from_avatar(avatar)
    return avatar, model


@pytest.fixture(scope="module")
def walk():
    from cha_core.motion.library import load_clip

    return load_clip("deepmimic_walk")


def test_keypoint_model_points_are_anatomical(body):
    _, model = body
    rest = dict(zip(FIT_LANDMARKS, model.rest_landmarks()))
    joints = dict(zip(SMPLX_BODY_JOINTS, model.rest_joints))
    assert rest["nose"][2] > rest["left_eye"][2] > rest["left_ear"][2]  # face points forward (+z)
    assert rest["left_ear"][0] > 0.05 > -0.05 > rest["right_ear"][0]
    assert rest["left_heel"][2] < joints["left_ankle"][2] < rest["left_foot_index"][2]
    assert rest["left_heel"][1] < joints["left_ankle"][1]
    assert joints["head"][1] < rest["left_eye"][1] < joints["head"][1] + 0.1


def test_landmark_to_smplx_mapping_shapes_and_confidence(body):
    _, model = body
    rng = np.random.default_rng(0)
    world = rng.normal(0.0, 0.3, (33, 3))
    visibility = np.full(33, 0.9)
    visibility[LANDMARK_INDEX["left_knee"]] = 0.1
    joints, confidence = landmarks_to_smplx(world, visibility, model)
    assert joints.shape == (22, 3) and confidence.shape == (22,)
    assert np.all((confidence >= 0) & (confidence <= 1))
    assert confidence[SMPLX_BODY_JOINTS.index("left_knee")] == pytest.approx(0.1)
    assert confidence[SMPLX_BODY_JOINTS.index("spine2")] == pytest.approx(0.45)
    np.testing.assert_allclose(joints[0], 0.5 * (world[23] + world[24]))
    np.testing.assert_allclose(joints[SMPLX_BODY_JOINTS.index("right_wrist")], world[16])
    targets, target_visibility = landmark_targets(world, visibility)
    assert targets.shape == (len(FIT_LANDMARKS), 3) and len(MEDIAPIPE_LANDMARKS) == 33
    with pytest.raises(ValueError, match="33"):
        landmarks_to_smplx(world[:20], visibility[:20], model)
    with pytest.raises(ValueError, match="NaN"):
        landmarks_to_smplx(np.full((33, 3), np.nan), visibility, model)


def test_mapping_of_the_model_s_own_points_recovers_its_joints(body):
    _, model = body
    fitter = KeypointFitter(model)
    pose = np.zeros((21, 3))
    pose[15, 2] = -1.2  # left shoulder down
    points = fitter.points(np.zeros(3), pose, np.zeros(3))
    world = np.zeros((33, 3))
    for name, point in zip(FIT_LANDMARKS, points):
        world[LANDMARK_INDEX[name]] = point
    joints, _ = landmarks_to_smplx(world, np.ones(33), model)
    truth = KeypointFitter(model, attachments=joint_attachments()).points(np.zeros(3), pose, np.zeros(3))
    errors = np.linalg.norm(joints - truth, axis=1)
    observed = [SMPLX_BODY_JOINTS.index(n) for n in ("left_wrist", "right_knee", "head", "neck", "spine2")]
    assert errors[observed].max() < 0.02


def test_fitter_kinematics_equal_smplx_joint_positions(body):
    from cha_core.body.smplx_adapter import smplx_joint_positions

    avatar, model = body
    rng = np.random.default_rng(1)
    pose = rng.normal(0.0, 0.4, (22, 3))
    transl = np.array([0.1, -0.2, 2.0])
    fitter = KeypointFitter(model, attachments=joint_attachments())
    ours = fitter.points(pose[0], pose[1:], transl)
    reference = smplx_joint_positions(avatar.skeleton, torch.as_tensor(pose[None, 0]), torch.as_tensor(pose[None, 1:]),
                                      transl=torch.as_tensor(transl[None]))[0].numpy()
    assert np.abs(ours - reference).max() < 1e-6


def test_fit_recovers_known_poses_from_noisy_joints(body, walk):
    _, model = body
    fitter = KeypointFitter(model, attachments=joint_attachments())
    rng = np.random.default_rng(2)
    errors = []
    for frame in (0, 10, 20, 30):
        params = walk.params(frame)
        orient = (FACING_CAMERA * Rotation.from_rotvec(params.global_orient)).as_rotvec()
        truth = fitter.points(orient, params.body_pose, np.array([0.0, 0.0, 3.0]))
        result = fitter.fit(truth + rng.normal(0.0, 0.005, truth.shape), np.ones(22))
        errors.append(mpjpe_mm(result.joints, truth))
        assert np.linalg.norm(result.transl - [0, 0, 3.0]) < 0.03
    assert max(errors) < 20.0, errors


def test_fit_to_landmark_points_and_yaw(body, walk):
    _, model = body
    fitter = KeypointFitter(model)
    joint_fitter = KeypointFitter(model, attachments=joint_attachments())
    params = walk.params(5)
    for yaw_deg in (0.0, 60.0, 150.0, -100.0):
        # Turning the body by +yaw about the up axis (-y in the optical frame).
        orient = (Rotation.from_rotvec(np.deg2rad(yaw_deg) * np.array([0.0, -1.0, 0.0])) * FACING_CAMERA
                  * Rotation.from_rotvec(params.global_orient)).as_rotvec()
        truth_yaw = yaw_from_global_orient(orient, "camera")
        points = fitter.points(orient, params.body_pose, np.zeros(3))
        result = fitter.fit(points, np.ones(len(points)))
        fitted_yaw = yaw_from_global_orient(result.global_orient, "camera")
        assert abs(np.rad2deg(wrap_angle(fitted_yaw - truth_yaw))) < 5.0
        truth_joints = joint_fitter.points(orient, params.body_pose, np.zeros(3))
        assert mpjpe_mm(result.joints, truth_joints, procrustes=True) < 40.0
        assert result.scale == pytest.approx(1.0, abs=0.01)
    assert abs(np.rad2deg(yaw_from_global_orient(FACING_CAMERA.as_rotvec(), "camera"))) < 1e-6


def test_warm_start_converges_in_few_iterations(body, walk):
    _, model = body
    fitter = KeypointFitter(model, attachments=joint_attachments())
    previous = None
    for frame in range(0, 12):
        params = walk.params(frame)
        orient = (FACING_CAMERA * Rotation.from_rotvec(params.global_orient)).as_rotvec()
        truth = fitter.points(orient, params.body_pose, np.zeros(3))
        if previous is None:
            previous = fitter.fit(truth, np.ones(22))
            continue
        warm = fitter.fit(truth, np.ones(22), previous=previous)
        full = fitter.fit(truth, np.ones(22))
        assert warm.iterations == FitConfig().warm_iterations < full.iterations
        assert mpjpe_mm(warm.joints, truth) < mpjpe_mm(full.joints, truth) + 5.0
        previous = warm


def test_fit_rejects_bad_targets(body):
    _, model = body
    fitter = KeypointFitter(model)
    points = model.rest_landmarks()
    with pytest.raises(ValueError, match="NaN"):
        fitter.fit(np.full_like(points, np.nan), np.ones(len(points)))
    with pytest.raises(ValueError, match="targets must be"):
        fitter.fit(points[:5], np.ones(5))
    hidden = np.ones(len(points))
    hidden[[FIT_LANDMARKS.index(n) for n in ("left_hip", "right_hip")]] = 0.0
    with pytest.raises(ValueError, match="torso"):
        fitter.fit(points, hidden)


def test_similarity_transform_recovers_scale_rotation_translation():
    rng = np.random.default_rng(3)
    source = rng.normal(size=(10, 3))
    rotation = Rotation.from_rotvec([0.3, -1.0, 2.0]).as_matrix()
    target = 1.7 * source @ rotation.T + [1.0, 2.0, 3.0]
    scale, fitted_rotation, translation = similarity_transform(source, target)
    assert scale == pytest.approx(1.7)
    np.testing.assert_allclose(fitted_rotation, rotation, atol=1e-9)
    np.testing.assert_allclose(translation, [1.0, 2.0, 3.0], atol=1e-9)
    assert mpjpe_mm(source, target, procrustes=True) < 1e-6
