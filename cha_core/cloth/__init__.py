"""Cloth separation (CHA Sec. III-B): 2D clothing segmentation, multi-frame joint vertex
classification (Eq. 8), garment regions and the inner body.

- `segmentation`: SegmentationNet (compact U-Net), Segmenter (inference), training (`cha train seg`).
- `classify`: multi-frame joint classification of canonical vertices, cleanup, garment submeshes.
- `inner_body`: head from the reconstruction + body model, merged by screened Poisson, skinned.
- `separation`: the separation stage end to end (separate_clothing: keyframes + canonical mesh ->
  inner body + typed, skinned garments).
- `recovery` (Sec. III-C, Eq. 9–13): static recovery of a reconstructed garment's rest state;
  recover_avatar runs the recovery stage over a separated avatar.
- `edge_collapse`: remeshing by edge collapse with the paper's cost C = L × K.
- `editing` (Fig. 10): virtual try-on (swap_garment), resize_garment, change_material, apply_edit.
"""
from cha_core.cloth.classify import (ClassifyConfig, GarmentRegion, KeyframeView, classify_mesh, garment_regions,
                                     label_vertices, one_hot_probabilities, pose_into_keyframes,
                                     skin_canonical_mesh, vertex_class_scores)
from cha_core.cloth.inner_body import InnerBodyConfig, build_inner_body
from cha_core.cloth.editing import (EDIT_OPS, apply_edit, change_material, describe_garments, find_garment,
                                    resize_garment, swap_garment)
from cha_core.cloth.edge_collapse import EdgeCollapseConfig, EdgeCollapseResult, collapse_edges
from cha_core.cloth.recovery import (AvatarRecoveryConfig, GarmentRecoveryReport, RecoveryConfig, RecoveryResult,
                                     clean_mesh, recover_avatar, recover_garment, recover_rest_state, wrinkle_energy)
from cha_core.cloth.separation import (Keyframe, SeparationConfig, SeparationResult, garment_type_of,
                                       keyframes_from_arrays, separate_clothing)
from cha_core.cloth.segmentation import Segmenter, SegmentationNet, SegmentationNetConfig

__all__ = ["AvatarRecoveryConfig", "GarmentRecoveryReport", "Keyframe", "SeparationConfig", "SeparationResult",
           "garment_type_of", "keyframes_from_arrays", "recover_avatar", "separate_clothing", "EdgeCollapseConfig", "EdgeCollapseResult", "RecoveryConfig", "RecoveryResult", "clean_mesh",
           "collapse_edges", "recover_garment", "recover_rest_state", "wrinkle_energy",
           "ClassifyConfig", "GarmentRegion", "InnerBodyConfig", "KeyframeView", "SegmentationNet",
           "SegmentationNetConfig", "Segmenter", "build_inner_body", "classify_mesh", "garment_regions",
           "label_vertices", "one_hot_probabilities", "pose_into_keyframes", "skin_canonical_mesh",
           "vertex_class_scores", "EDIT_OPS", "apply_edit", "change_material", "describe_garments",
           "find_garment", "resize_garment", "swap_garment"]
