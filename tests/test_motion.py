"""Motion loading (CMU BVH, DeepMimic) and retargeting to SMPL-X."""
from __future__ import annotations

import functools

import numpy as np
import pytest
from scipy.spatial.transform import Rotation


from cha_core.motion import library  # noqa: E402
from cha_ros import motion_cli  # noqa: E402
from cha_core.motion.bvh import CMU_JOINT_MAP, load_bvh  # noqa: E402
from cha_core.motion.deepmimic import DEEPMIMIC_JOINT_MAP, load_deepmimic  # noqa: E402
from cha_core.motion.retarget import (  # noqa: E402
                                      CHAIN_BONES, SourceMotion, bone_angle_errors_deg, clip_joint_positions, joint_errors_mm,
                                      quaternion_slerp, retarget)
from cha_core.body.smplx_layout import SMPLX_BODY_JOINTS  # noqa: E402

CMU_CLIP = library.CMU_DIRECTORY / "scaled_131_01.bvh.gz"
DEEPMIMIC_WALK = library.deepmimic_directory() / "humanoid3d_walk.txt"


@pytest.fixture(scope="module")
def cmu_source() -> SourceMotion:
    return load_bvh(CMU_CLIP)


@pytest.fixture(scope="module")
def walk_source() -> SourceMotion:
    return load_deepmimic(DEEPMIMIC_WALK)


@pytest.fixture(scope="module")
def anny_body():
    """(skeleton, T-pose joints) of the default anny body."""
    from cha_core.body.anny_backend import AnnyBody

    return AnnyBody().skeleton(), library.anny_tpose_joints()


def test_slerp_follows_the_great_circle_and_the_short_arc():
    start = Rotation.identity().as_quat()
    end = Rotation.from_rotvec([0.0, 0.0, np.radians(170.0)]).as_quat()
    middle = Rotation.from_quat(quaternion_slerp(start[None], end[None], np.array([0.5]))[0])
    assert np.allclose(middle.as_rotvec(), [0.0, 0.0, np.radians(85.0)], atol=1e-9)
    flipped = quaternion_slerp(start[None], -end[None], np.array([0.5]))[0]
    assert np.allclose(Rotation.from_quat(flipped).as_rotvec(), [0.0, 0.0, np.radians(85.0)], atol=1e-9)
    # Resampling a source interpolates on the great circle; Euler lerp would be 19.5 deg off.
    turn = Rotation.from_euler("ZYX", [90.0, 90.0, 0.0], degrees=True)
    source = SourceMotion("turn", ["root"], np.array([-1]), np.zeros((1, 3)),
                          np.stack([start, turn.as_quat()])[:, None], np.zeros((2, 3)), np.array([0.0, 1.0]))
    halfway = Rotation.from_quat(source.resample(2.0).rotations[1, 0])
    assert np.degrees(halfway.magnitude()) == pytest.approx(60.0, abs=1e-9)
    assert np.allclose(halfway.as_rotvec(), turn.as_rotvec() / 2, atol=1e-9)
    euler_lerp = Rotation.from_euler("ZYX", [45.0, 45.0, 0.0], degrees=True)
    assert np.degrees((halfway.inv() * euler_lerp).magnitude()) == pytest.approx(19.47, abs=0.01)


def test_bvh_loads_the_cmu_skeleton(cmu_source):
    assert len(cmu_source.joint_names) == 31 and cmu_source.joint_names[0] == "Hips"
    assert len(cmu_source.times) == 995
    assert np.diff(cmu_source.times).mean() == pytest.approx(1 / 120, rel=1e-3)
    knee = cmu_source.offsets[cmu_source.index("LeftKnee")]
    assert np.linalg.norm(knee) == pytest.approx(0.4115, abs=1e-3)   # metres
    assert 0.85 < cmu_source.root_positions[:, 1].mean() < 1.05      # y up, hips about 0.95 m high


def test_cmu_resamples_to_30_fps_and_tracks_the_source(cmu_source):
    clip = retarget(cmu_source, CMU_JOINT_MAP)
    assert clip.fps == 30.0 and clip.frame_count == 249
    assert clip.body_pose.shape == (249, 21, 3) and clip.global_orient.shape == (249, 3)
    for values in (clip.global_orient, clip.body_pose, clip.transl):
        assert np.all(np.isfinite(values))
    assert np.allclose(clip.transl[0], cmu_source.root_positions[0])
    mean_mm, max_mm, _ = joint_errors_mm(clip_joint_positions(clip), clip.source_joints)
    assert mean_mm < 15.0 and max_mm < 60.0
    chain_angles = bone_angle_errors_deg(clip_joint_positions(clip), clip.source_joints)
    assert chain_angles[np.asarray(CHAIN_BONES) - 1].max() < 0.05
    params = clip.params(100)
    assert params.body_pose.dtype == np.float32 and params.body_pose.shape == (21, 3)


def test_cmu_body_faces_its_walking_direction(cmu_source):
    clip = retarget(cmu_source, CMU_JOINT_MAP)
    velocity = np.gradient(clip.transl, axis=0) * clip.fps
    horizontal = velocity[:, [0, 2]]
    moving = np.linalg.norm(horizontal, axis=1) > 0.5
    forward = Rotation.from_rotvec(clip.global_orient).apply([0.0, 0.0, 1.0])[:, [0, 2]]
    cosine = np.sum(forward * horizontal, axis=1) / np.linalg.norm(forward, axis=1) / np.linalg.norm(horizontal, axis=1)
    assert moving.sum() > 50 and np.median(cosine[moving]) > 0.8


def test_deepmimic_walk_frames_axes_and_exact_fk(walk_source):
    assert len(walk_source.joint_names) == 15 and len(walk_source.times) == 39
    clip = retarget(walk_source, DEEPMIMIC_JOINT_MAP)
    assert clip.frame_count == 39   # 38 steps of 0.033332 s
    mean_mm, max_mm, _ = joint_errors_mm(clip_joint_positions(clip), clip.source_joints)
    assert max_mm < 1e-3
    # The walk heads along DeepMimic +x, which is SMPL-X +z (forward), and the body faces it.
    travel = clip.transl[-1] - clip.transl[0]
    assert travel[2] > 0.8 and abs(travel[0]) < 0.2
    forward = Rotation.from_rotvec(clip.global_orient).apply([0.0, 0.0, 1.0])
    assert forward[:, 2].mean() > 0.9
    # The knee is a hinge about the body's lateral (x) axis.
    knee = clip.body_pose[:, SMPLX_BODY_JOINTS.index("right_knee") - 1]
    bent = np.linalg.norm(knee, axis=1) > 0.3
    assert bent.any() and np.all(np.abs(knee[bent, 0]) / np.linalg.norm(knee[bent], axis=1) > 0.99)


def test_rest_pose_retargets_to_the_zero_pose(walk_source):
    rest = SourceMotion("rest", walk_source.joint_names, walk_source.parents, walk_source.offsets,
                        np.tile([0.0, 0.0, 0.0, 1.0], (2, 15, 1)), np.zeros((2, 3)), np.array([0.0, 0.1]))
    first = retarget(rest, DEEPMIMIC_JOINT_MAP)
    same_rest = retarget(rest, DEEPMIMIC_JOINT_MAP, target_rest_joints=first.source_joints[0])
    assert np.abs(same_rest.full_pose()).max() < 1e-9
    # With the canonical T-pose the hanging arms turn the T-pose's +x upper arm straight down.
    world = Rotation.from_rotvec(first.global_orient[0])
    for joint in ("spine1", "spine2", "spine3", "left_collar", "left_shoulder"):
        world = world * Rotation.from_rotvec(first.body_pose[0, SMPLX_BODY_JOINTS.index(joint) - 1])
    assert np.allclose(world.apply([1.0, 0.0, 0.0]), [0.0, -1.0, 0.0], atol=1e-9)


LIMBS: dict[str, list[tuple[str, str]]] = {
    "upper arm": [("left_shoulder", "left_elbow"), ("right_shoulder", "right_elbow")],
    "forearm": [("left_elbow", "left_wrist"), ("right_elbow", "right_wrist")],
    "thigh": [("left_hip", "left_knee"), ("right_hip", "right_knee")],
    "shin": [("left_knee", "left_ankle"), ("right_knee", "right_ankle")],
    "spine": [("spine1", "spine2"), ("spine2", "spine3"), ("spine3", "neck")],
    "neck": [("neck", "head")],
}
COLLAR_BONES = [SMPLX_BODY_JOINTS.index(side + "_shoulder") for side in ("left", "right")]


def limb_angles_deg(points: np.ndarray, reference: np.ndarray) -> dict[str, np.ndarray]:
    """Per limb, (T, bones) angles (deg) between its bones in points (T, 22, 3) and in reference."""
    angles = {}
    for limb, bones in LIMBS.items():
        head = [SMPLX_BODY_JOINTS.index(start) for start, _ in bones]
        tail = [SMPLX_BODY_JOINTS.index(end) for _, end in bones]
        ours, theirs = points[:, tail] - points[:, head], reference[:, tail] - reference[:, head]
        cross = np.linalg.norm(np.cross(ours, theirs), axis=-1)
        angles[limb] = np.degrees(np.arctan2(cross, np.sum(ours * theirs, axis=-1)))
    return angles


@functools.lru_cache(maxsize=None)
def anny_clip(name: str):
    """(clip retargeted to the default anny body, anny's posed joints (T, 22, 3))."""
    clip = library.load_clip(name)
    return clip, library.anny_joint_positions(clip)


WALKS = ["cmu_131_01", "cmu_131_02", "deepmimic_walk", "deepmimic_backflip"]


@pytest.mark.parametrize("name", WALKS)
def test_retargeted_anny_body_follows_the_source(name, anny_body):
    _, tpose = anny_body
    clip, positions = anny_clip(name)
    # Every limb bone of anny points where the source's does, whatever the proportions.
    for limb, angles in limb_angles_deg(positions, clip.source_joints).items():
        assert angles.mean(axis=0).max() < 5.0 and angles.max() < 15.0, (limb, angles.mean(axis=0), angles.max())
    # Chain bones are exact, except the collar bones, which keep anny's own clavicle direction.
    angles = bone_angle_errors_deg(positions, clip.source_joints)
    exact = [bone for bone in CHAIN_BONES if bone not in COLLAR_BONES]
    assert angles[np.asarray(exact) - 1].max() < 0.05
    mean_mm, _, _ = joint_errors_mm(positions, clip.source_joints)
    # What the differing proportions alone cost: the two T-poses compared the same way.
    proportion_mm, _, _ = joint_errors_mm(tpose[None], clip.rest_joints[None])
    assert mean_mm < proportion_mm + 20.0


@pytest.mark.parametrize("name, walk_frames", [("cmu_131_01", slice(140, 181)), ("cmu_131_02", slice(70, 281)),
                                               ("deepmimic_walk", slice(None))])
def test_walking_arms_hang_with_plausible_shoulder_rotations(name, walk_frames):
    clip, positions = anny_clip(name)
    pose = clip.body_pose[walk_frames]
    for side, sign in (("left", -1.0), ("right", 1.0)):
        collar = pose[:, SMPLX_BODY_JOINTS.index(side + "_collar") - 1]
        shoulder = pose[:, SMPLX_BODY_JOINTS.index(side + "_shoulder") - 1]
        elbow = pose[:, SMPLX_BODY_JOINTS.index(side + "_elbow") - 1]
        # Hanging arms: the shoulder turns the T-pose arm down about z (left -z, right +z), the
        # collar barely moves (the clavicle shrug of a bone-matched collar was ~60 deg).
        assert np.linalg.norm(collar, axis=1).max() < 0.35
        assert 1.0 < sign * shoulder[:, 2].mean() < 1.7
        assert np.median(np.linalg.norm(shoulder, axis=1)) < 1.8
        # The elbow is a hinge about the T-pose's vertical axis (the forearm bends forward).
        bent = np.linalg.norm(elbow, axis=1) > 0.3
        assert bent.sum() > 5 and np.all(sign * elbow[bent, 1] / np.linalg.norm(elbow[bent], axis=1) > 0.99)
        shoulder_y = positions[:, SMPLX_BODY_JOINTS.index(side + "_shoulder"), 1]
        wrist_y = positions[:, SMPLX_BODY_JOINTS.index(side + "_wrist"), 1]
        assert np.mean(wrist_y[walk_frames] < shoulder_y[walk_frames]) > 0.9
        # Over the whole clip anny raises a hand exactly as often as the source does.
        source = clip.source_joints
        source_below = source[:, SMPLX_BODY_JOINTS.index(side + "_wrist"), 1] < \
            source[:, SMPLX_BODY_JOINTS.index(side + "_shoulder"), 1]
        assert abs(np.mean(wrist_y < shoulder_y) - np.mean(source_below)) < 0.03


def test_library_lists_and_sorts_clips(capsys):
    names = library.list_clips()
    assert sum(name.startswith("deepmimic_") for name in names) == 15
    assert {"cmu_131_01", "cmu_131_02"} <= set(names)
    assert motion_cli.main(["list"]) == 0
    rows = [line.split() for line in capsys.readouterr().out.splitlines()[1:]]
    speeds = [float(row[3]) for row in rows]
    assert len(rows) == len(names) and speeds == sorted(speeds)
    backflip = next(row for row in rows if row[0] == "deepmimic_backflip")
    assert int(backflip[2]) == 53 and float(backflip[1]) == pytest.approx(1.73, abs=0.01)
    with pytest.raises(KeyError):
        library.load_clip("no_such_clip")


def test_hinge_axis_and_twist_put_the_flexion_axis_on_the_source_elbow():
    from cha_core.motion.retarget import hinge_axis, minimal_rotation, twist_to_hinge

    axis = np.array([-np.sqrt(0.75), 0.0, 0.5])   # CMU's left elbow: 30 deg off the lateral axis
    angles = np.radians(np.linspace(5.0, 110.0, 20))[:, None]
    assert np.allclose(hinge_axis(Rotation.from_rotvec(angles * axis).as_quat()), axis, atol=1e-9)
    assert np.allclose(hinge_axis(Rotation.from_rotvec(-angles * axis).as_quat()), -axis, atol=1e-9)
    assert hinge_axis(Rotation.from_rotvec(np.radians(5.0) * angles / angles.max() * axis).as_quat()) is None
    # T-pose left arm (+x, flexing about -y) onto a hanging source arm (-y) flexing about `axis`.
    bone, down = np.array([1.0, 0.0, 0.0]), np.array([0.0, -1.0, 0.0])
    aligned = twist_to_hinge(minimal_rotation(bone, down), bone, down, axis)
    assert np.allclose(aligned @ bone, down, atol=1e-12)
    assert np.allclose(aligned @ np.array([0.0, -1.0, 0.0]), axis, atol=1e-12)
    assert np.allclose(twist_to_hinge(np.eye(3), bone, down, None), np.eye(3))


def test_bvh_reads_a_compressed_file_as_its_text(cmu_source, tmp_path):
    import gzip

    plain = tmp_path / "scaled_131_01.bvh"
    plain.write_bytes(gzip.decompress(CMU_CLIP.read_bytes()))
    source = load_bvh(plain)
    assert source.joint_names == cmu_source.joint_names
    np.testing.assert_array_equal(source.root_positions, cmu_source.root_positions)
    np.testing.assert_array_equal(source.rotations, cmu_source.rotations)


def test_every_clip_a_recipe_names_ships_with_the_repo():
    """The dynamics recipe and its held-out clips, the image sets' pose pool and the demo bag's
    walk all load from the repo (the CMU clips in cha_core/motion/data, the rest in pybullet)."""
    from cha_core.data.demo_scene import DemoConfig
    from cha_core.data.frames import UPRIGHT_CLIPS
    from cha_core.dynamics.sequences import DEFAULT_CLIPS, HELD_OUT_CLIPS

    named = set(DEFAULT_CLIPS) | set(HELD_OUT_CLIPS) | set(UPRIGHT_CLIPS) | {DemoConfig().walk_clip}
    assert named <= set(library.list_clips())
