"""Compact avatar stream for telepresence (numpy; no ROS).

- `cha_core.stream.codec`: StreamEncoder / StreamDecoder: per frame the body pose and the garments'
  deviation from their skinned pose, coded against the previous frame with a smooth per-garment
  basis, a bounded residual and zstd/lzma/zlib, with a keyframe every `keyframe_interval` frames.
"""
from cha_core.stream.codec import (CODEC_NAME, COMPRESSORS, DecodedFrame, EncodedFrame, StreamConfig, StreamDecoder,
                                   StreamEncoder, parse_header)

__all__ = ["CODEC_NAME", "COMPRESSORS", "DecodedFrame", "EncodedFrame", "StreamConfig", "StreamDecoder",
           "StreamEncoder", "parse_header"]
