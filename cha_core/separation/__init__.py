"""Garment separation (CHA Sec. III-B): 2D clothing segmentation, multi-frame joint vertex
classification (Eq. 8), garment regions and the inner body.

- `segmentation`: SegmentationNet (compact U-Net), Segmenter (inference), training (`cha train seg`).
- `classify`: multi-frame joint classification of canonical vertices, cleanup, garment submeshes.
- `inner_body`: head from the reconstruction + body model, merged by screened Poisson, skinned.
- `separate`: the separation stage end to end (separate_clothing: keyframes + canonical mesh ->
  inner body + typed, skinned garments).
"""
from cha_core.separation.classify import (ClassifyConfig, GarmentRegion, KeyframeView, classify_mesh,
                                          garment_regions, label_vertices, one_hot_probabilities,
                                          pose_into_keyframes, skin_canonical_mesh, vertex_class_scores)
from cha_core.separation.inner_body import InnerBodyConfig, build_inner_body
from cha_core.separation.seg_model import SegmentationNet, SegmentationNetConfig
from cha_core.separation.segmentation import Segmenter
from cha_core.separation.separate import (Keyframe, SeparationConfig, SeparationResult, garment_type_of,
                                          keyframes_from_arrays, separate_clothing)

__all__ = ["ClassifyConfig", "GarmentRegion", "InnerBodyConfig", "Keyframe", "KeyframeView", "SegmentationNet",
           "SegmentationNetConfig", "Segmenter", "SeparationConfig", "SeparationResult", "build_inner_body",
           "classify_mesh", "garment_regions", "garment_type_of", "keyframes_from_arrays", "label_vertices",
           "one_hot_probabilities", "pose_into_keyframes", "separate_clothing", "skin_canonical_mesh",
           "vertex_class_scores"]
