"""`cha motion errors`: retargeting error of every motion clip on the default anny body."""
from __future__ import annotations

from cha_core.motion.library import anny_joint_positions, list_clips, load_clip


def print_retarget_errors(fps: float) -> None:
    """Per clip: joint error mean / max (mm) and the worst limb bone's mean direction error (deg) on anny.

    The direction error covers the limb and spine bones (thighs, shins, feet, upper arms,
    forearms, hands, spine, neck, head). The bones that only place a branch (pelvis -> hips,
    spine3 -> collars, collars -> shoulders) keep anny's rest geometry by design (see
    cha_core/motion/retarget.py) and differ from the sources' by up to ~60°.
    """
    from cha_core.motion.retarget import bone_angle_errors_deg, joint_errors_mm
    from cha_core.body.smplx_layout import SMPLX_BODY_JOINTS

    branch_bones = ("hip", "collar", "shoulder")
    limbs = [index - 1 for index, joint in enumerate(SMPLX_BODY_JOINTS)
             if index and not joint.endswith(branch_bones)]
    print(f"{'clip':<26} {'joint mean mm':>13} {'joint max mm':>12} {'worst limb deg':>14}")
    for name in list_clips():
        clip = load_clip(name, fps=fps)
        joints = anny_joint_positions(clip)
        mean_mm, max_mm, _ = joint_errors_mm(joints, clip.source_joints)
        worst_bone = float(bone_angle_errors_deg(joints, clip.source_joints)[limbs].max())
        print(f"{name:<26} {mean_mm:>13.1f} {max_mm:>12.1f} {worst_bone:>14.1f}")
