"""Real motion clips (CMU BVH, DeepMimic) retargeted to SMPL-X body parameters."""
from cha_core.motion.bvh import CMU_JOINT_MAP, load_bvh
from cha_core.motion.deepmimic import DEEPMIMIC_JOINT_MAP, load_deepmimic
from cha_core.motion.retarget import MotionClip, SourceMotion, retarget

__all__ = ["CMU_JOINT_MAP", "DEEPMIMIC_JOINT_MAP", "MotionClip", "SourceMotion", "load_bvh",
           "load_deepmimic", "retarget"]
