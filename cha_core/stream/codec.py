"""The compact avatar stream: body pose plus the garments' deviation from their skinned pose.

The receiver holds the latched avatar (rest garments, skeleton, skin weights), so a frame carries
only what skinning cannot predict:

- the pose: the SMPL-X rotations (axis-angle, POSE_FIELDS) quantised with `pose_step_rad` and
  the root translation with `transl_step_m`;
- the garments' deviation D_t = garments_t − skinned(pose_t) (V, 3), coded against the receiver's
  own reconstruction D̂ of the previous frame (closed loop: the sender runs the decoder, so no
  error accumulates): the change Δ = D_t − D̂_{t−1} (keyframes: Δ = D_t) is fitted by a smooth
  per-garment basis (DeviationBasis: coarse nodes farthest-point sampled on the rest garment,
  each vertex interpolating its nearest nodes, cha_core.dynamics.graph.coarse_level), whose
  coefficients are quantised with `coefficient_step_m`; what the basis misses is quantised with
  `residual_step_m`, except at vertices where it is shorter than `dead_zone_m` (those get none).
  Every garment vertex is therefore within StreamConfig.error_bound_m = max(dead_zone_m,
  √3 / 2 · residual_step_m) of the sender's, whatever the motion;
- integers packed at the narrowest width that holds them (int8/16/32), planar per axis, then
  compressed (zstd, lzma or zlib).

A keyframe (every `keyframe_interval` frames) needs no previous frame, so a receiver that joins
late or loses a frame resynchronises at the next one. Payload layout (little-endian): HEADER,
the garments' vertex counts (uint32 each), then the compressed body (_pack_sections: pose and
coefficient integers dense, the residual sparse).

    encoder = StreamEncoder(avatar, StreamConfig())
    payload = encoder.encode(params, garments).payload      # bytes, ~1-2 kB per frame
    decoder = StreamDecoder(avatar)
    frame = decoder.decode(payload)   # DecodedFrame, or None while waiting for a keyframe
"""
from __future__ import annotations

import lzma
import struct
import zlib
from dataclasses import dataclass, field

import numpy as np
from scipy import sparse
from scipy.sparse.linalg import splu

from cha_core.config import setting
from cha_core.avatar.model import Avatar
from cha_core.body.smplx_layout import SmplxParams
from cha_core.drive.poser import AvatarPoser
from cha_core.dynamics.graph import coarse_level

try:
    import zstandard
except ImportError:  # zstd is optional: lzma and zlib are in the standard library
    zstandard = None

CODEC_NAME = "cha-deviation-v1"
MAGIC = b"CHAS"
FORMAT_VERSION = 1
COMPRESSORS = ("zstd", "lzma", "zlib")
POSE_FIELDS: tuple[tuple[str, tuple[int, ...]], ...] = (
    ("global_orient", (3,)), ("body_pose", (21, 3)), ("left_hand_pose", (15, 3)), ("right_hand_pose", (15, 3)),
    ("jaw_pose", (3,)), ("leye_pose", (3,)), ("reye_pose", (3,)))
"""The rotations a frame carries, in payload order (then transl)."""
POSE_VALUES = sum(int(np.prod(shape)) for _, shape in POSE_FIELDS) + 3
KEYFRAME_FLAG = 1
HEADER = struct.Struct("<4sBBBBIIIHHffffffII")
"""magic, format version, flags (bit 0: keyframe), compressor index (COMPRESSORS), basis_k,
sequence, reference (the sequence this frame is predicted from; its own for a keyframe), total
garment vertices, garment count, pose values, pose_step_rad, transl_step_m, coefficient_step_m,
residual_step_m, basis_ratio, velocity, compressed body length (bytes), CRC-32 of the compressed body."""
_WIDTHS = {1: np.int8, 2: np.int16, 4: np.int32}
_DECOMPRESS_ERRORS = (zlib.error, lzma.LZMAError) + ((zstandard.ZstdError,) if zstandard is not None else ())


@dataclass(frozen=True)
class StreamConfig:
    """Coding settings of a StreamEncoder (the decoder reads them from each payload).

    pose_step_rad / transl_step_m: quantisation of the rotations (rad) and the root translation (m);
    coefficient_step_m: of the basis coefficients (m); residual_step_m: of what the basis misses (m):
    the bound on each garment coordinate's error is half of it; basis_ratio: coarse basis nodes per
    garment vertex (0 = no basis, the residual carries everything); basis_k: nodes each vertex
    interpolates; keyframe_interval: frames from one keyframe to the next (1 = keyframes only);
    predict: code each frame against the previous one (False: every frame on its own, like a keyframe);
    velocity: the prediction extrapolates the deviation's last change by this factor (0 = the previous
    frame's deviation itself; 1 = constant velocity); dead_zone_m: a vertex whose residual (what the
    basis misses, m) is shorter than this gets none (its error is then below dead_zone_m);
    compressor: one of COMPRESSORS; level: its level (zstd 1-22, lzma 0-9, zlib 0-9).
    Steps, basis_ratio and velocity are rounded to float32, as the payload header stores them.
    """

    pose_step_rad: float = setting(1e-4, "quantisation of the SMPL-X rotations, rad")
    transl_step_m: float = setting(1e-4, "quantisation of the root translation, m")
    coefficient_step_m: float = setting(2e-3, "quantisation of the garment basis coefficients, m")
    residual_step_m: float = setting(5e-3, "quantisation of what the basis misses, m")
    basis_ratio: float = setting(0.1, "coarse basis nodes per garment vertex (0: no basis, residual only)")
    basis_k: int = setting(3, "basis nodes each garment vertex interpolates")
    keyframe_interval: int = setting(30, "frames from one keyframe to the next (1: keyframes only; 30 at 30 Hz: a "
                                         "late or lossy receiver resynchronises within 1 s)")
    predict: bool = setting(True, "code each frame against the previous one (false: every frame on its own)")
    velocity: float = setting(0.0, "the prediction extrapolates the deviation's last change by this factor "
                                   "(0: none; measured worse)")
    dead_zone_m: float = setting(4.5e-3, "vertices whose residual is shorter than this get none, m (bound on any "
                                         "garment vertex: max(dead zone, 0.866 residual step))")
    compressor: str = setting("zstd", "entropy coder: zstd, lzma or zlib")
    level: int = setting(19, "the compressor's level (zstd 1-22, lzma 0-9, zlib 0-9)")

    def __post_init__(self) -> None:
        for name in ("pose_step_rad", "transl_step_m", "coefficient_step_m", "residual_step_m", "basis_ratio",
                     "velocity"):
            value = getattr(self, name)
            if not np.isfinite(value) or (value <= 0 and name in ("pose_step_rad", "transl_step_m",
                                                                   "coefficient_step_m", "residual_step_m")):
                raise ValueError(f"{name} must be finite and > 0, got {value}")
            # the payload header stores them as float32: both ends compute with the same values
            object.__setattr__(self, name, float(np.float32(value)))
        if not (0.0 <= self.basis_ratio <= 1.0):
            raise ValueError(f"basis_ratio must lie in [0, 1], got {self.basis_ratio}")
        if not 1 <= self.basis_k <= 255:
            raise ValueError(f"basis_k must lie in [1, 255], got {self.basis_k}")
        if not (np.isfinite(self.dead_zone_m) and self.dead_zone_m >= 0):
            raise ValueError(f"dead_zone_m must be finite and >= 0, got {self.dead_zone_m}")
        if not 0.0 <= self.velocity <= 1.0:
            raise ValueError(f"velocity must lie in [0, 1], got {self.velocity}")
        if self.keyframe_interval < 1:
            raise ValueError(f"keyframe_interval must be >= 1, got {self.keyframe_interval}")
        if self.compressor not in COMPRESSORS:
            raise ValueError(f"compressor must be one of {COMPRESSORS}, got {self.compressor!r}")
        if self.compressor == "zstd" and zstandard is None:
            raise ValueError("compressor 'zstd' needs the zstandard package (pip install zstandard); "
                             "use 'lzma' or 'zlib'")

    @property
    def error_bound_m(self) -> float:
        """The most any garment vertex of a decoded frame can lie from the sender's, m."""
        return max(self.dead_zone_m, 0.5 * np.sqrt(3.0) * self.residual_step_m)


def _compress(data: bytes, compressor: str, level: int) -> bytes:
    if compressor == "zstd":
        return zstandard.ZstdCompressor(level=level).compress(data)
    if compressor == "lzma":
        return lzma.compress(data, preset=level)
    return zlib.compress(data, level)


def _decompress(data: bytes, compressor: str, limit: int) -> bytes:
    """Decompress at most limit + 1 bytes (a longer body is reported by the caller's length check)."""
    try:
        if compressor == "zstd":
            if zstandard is None:
                raise ValueError("payload is zstd-compressed and the zstandard package is not installed")
            announced = zstandard.frame_content_size(data)
            if announced > limit:
                raise ValueError(f"zstd frame announces {announced} bytes, the avatar's frame needs at most {limit}")
            return zstandard.ZstdDecompressor().decompressobj().decompress(data)
        if compressor == "lzma":
            return lzma.LZMADecompressor().decompress(data, max_length=limit + 1)
        return zlib.decompressobj().decompress(data, limit + 1)
    except _DECOMPRESS_ERRORS as error:
        raise ValueError(f"payload does not decompress ({compressor}): {error}") from error


def _narrowest(values: np.ndarray) -> int:
    """Bytes per integer (1, 2 or 4) that hold every value of the int64 array."""
    if values.size == 0:
        return 1
    low, high = int(values.min()), int(values.max())
    for width, dtype in _WIDTHS.items():
        limits = np.iinfo(dtype)
        if limits.min <= low and high <= limits.max:
            return width
    raise ValueError(f"quantised values {low}..{high} exceed int32: use a coarser step")


def _pack_sections(pose: np.ndarray, coefficients: np.ndarray, residual: np.ndarray) -> bytes:
    """The uncompressed body: the pose and coefficient integers dense, the residual (mostly zeros)
    sparse: the gaps between its non-zero entries (uint8; a gap >= 255 is 255 then a uint32 in the
    escape list) and their values. Layout: widths of pose, coefficients, residual values (3 bytes),
    non-zero count, escape count (uint32 each), pose, coefficients, gaps, escapes, values."""
    nonzero = np.flatnonzero(residual)
    gaps = np.diff(nonzero, prepend=-1) - 1
    escapes = gaps[gaps >= 255].astype("<u4")
    values = residual[nonzero]
    widths = [_narrowest(pose), _narrowest(coefficients), _narrowest(values)]
    return b"".join([bytes(widths), struct.pack("<II", len(nonzero), len(escapes)),
                     pose.astype(_WIDTHS[widths[0]]).tobytes(), coefficients.astype(_WIDTHS[widths[1]]).tobytes(),
                     np.minimum(gaps, 255).astype(np.uint8).tobytes(), escapes.tobytes(),
                     values.astype(_WIDTHS[widths[2]]).tobytes()])


def _max_body_bytes(pose_count: int, coefficient_count: int, residual_count: int) -> int:
    return 11 + 4 * (pose_count + coefficient_count) + 9 * residual_count


def _unpack_sections(body: bytes, pose_count: int, coefficient_count: int, residual_count: int
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(pose, coefficients, residual) int64 of a body of _pack_sections; ValueError when malformed."""
    if len(body) < 11 or any(width not in _WIDTHS for width in body[:3]):
        raise ValueError("payload body has no valid section header")
    pose_width, coefficient_width, value_width = body[:3]
    nonzero, escape_count = struct.unpack_from("<II", body, 3)
    if nonzero > residual_count or escape_count > nonzero:
        raise ValueError(f"payload announces {nonzero} residual entries ({escape_count} escapes) "
                         f"for {residual_count} coordinates")
    expected = (11 + pose_width * pose_count + coefficient_width * coefficient_count + nonzero
                + 4 * escape_count + value_width * nonzero)
    if len(body) != expected:
        raise ValueError(f"payload body is {len(body)} bytes, its sections need {expected}")
    offset = 11
    sections = []
    for dtype, count in ((_WIDTHS[pose_width], pose_count), (_WIDTHS[coefficient_width], coefficient_count),
                         (np.uint8, nonzero), ("<u4", escape_count), (_WIDTHS[value_width], nonzero)):
        array = np.frombuffer(body, dtype, count, offset)
        offset += array.nbytes
        sections.append(array.astype(np.int64))
    pose, coefficients, gaps, escapes, values = sections
    escaped = np.flatnonzero(gaps == 255)
    if len(escaped) != escape_count or np.any(escapes < 255):
        raise ValueError("payload residual escapes do not match its gaps")
    gaps[escaped] = escapes
    positions = np.cumsum(gaps + 1) - 1
    if nonzero and positions[-1] >= residual_count:
        raise ValueError(f"payload residual entry at {positions[-1]} beyond {residual_count} coordinates")
    residual = np.zeros(residual_count, np.int64)
    residual[positions] = values
    return pose, coefficients, residual


def _planar(values: np.ndarray) -> np.ndarray:
    """(n, 3) -> axis-major flat (3n,) (each axis' values together compress better)."""
    return np.ascontiguousarray(values.reshape(-1, 3).T).reshape(-1)


def _interleaved(values: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(values.reshape(3, -1).T)


def pose_vector(params: SmplxParams) -> tuple[np.ndarray, np.ndarray]:
    """(rotations (POSE_VALUES − 3,) rad, transl (3,) m) of params, float64, in payload order."""
    rotations = [np.asarray(getattr(params, name), np.float64).reshape(-1) for name, _ in POSE_FIELDS]
    return np.concatenate(rotations), np.asarray(params.transl, np.float64).reshape(3)


def params_from_pose(rotations: np.ndarray, transl: np.ndarray) -> SmplxParams:
    """SmplxParams carrying the pose of pose_vector (betas, expression, confidences at defaults)."""
    values, start = {}, 0
    for name, shape in POSE_FIELDS:
        size = int(np.prod(shape))
        values[name] = rotations[start:start + size].reshape(shape).astype(np.float32)
        start += size
    return SmplxParams(**values, transl=np.asarray(transl, np.float32).reshape(3))


class DeviationBasis:
    """A smooth basis (V, C) of one garment's deviation field, from its rest vertices (V, 3).

    C = coarse_level's node count for `ratio` (no basis: C = 0 when ratio is 0); each vertex
    interpolates its `k` nearest nodes. `fit` is the least-squares coefficient fit (C, 3) of a
    field (V, 3) (sparse normal equations, LU-factored once, with a 1e-6 relative ridge so that
    nodes with little support stay determined); `evaluate` maps coefficients back to (V, 3).
    """

    def __init__(self, rest_vertices: np.ndarray, ratio: float, k: int):
        rest = np.asarray(rest_vertices, np.float64)
        self.vertex_count = len(rest)
        if ratio == 0.0 or len(rest) == 0:
            self.size, self._matrix, self._solver = 0, None, None
            return
        level = coarse_level(rest, ratio, k, min_nodes=min(8, len(rest)))
        neighbours = level.interpolation_index.shape[1]
        self.size = len(level.nodes)
        self._matrix = sparse.csr_matrix(
            (level.interpolation_weight.reshape(-1).astype(np.float64),
             (np.repeat(np.arange(len(rest)), neighbours), level.interpolation_index.reshape(-1))),
            shape=(len(rest), self.size))
        normal = (self._matrix.T @ self._matrix).tocsc()
        ridge = 1e-6 * max(float(normal.diagonal().sum()) / self.size, 1e-12)
        # sparse LU of the (sparse) normal matrix: dense BLAS products and solves of this size took
        # 15-50 ms per garment with OpenBLAS threads spinning on two loaded cores
        self._solver = splu((normal + ridge * sparse.identity(self.size, format="csc")).tocsc())

    def fit(self, field: np.ndarray) -> np.ndarray:
        """Least-squares coefficients (C, 3) of a field (V, 3)."""
        if self.size == 0:
            return np.zeros((0, 3))
        return self._solver.solve(np.asarray(self._matrix.T @ np.asarray(field, np.float64)))

    def evaluate(self, coefficients: np.ndarray) -> np.ndarray:
        """The field (V, 3) of coefficients (C, 3)."""
        if self.size == 0:
            return np.zeros((self.vertex_count, 3))
        return self._matrix @ coefficients


@dataclass(frozen=True)
class FrameHeader:
    """The fixed part of a payload, parsed and checked (see HEADER)."""

    keyframe: bool
    compressor: str
    sequence: int
    reference: int
    garment_vertex_counts: tuple[int, ...]
    pose_step_rad: float
    transl_step_m: float
    coefficient_step_m: float
    residual_step_m: float
    basis_ratio: float
    basis_k: int
    velocity: float
    body: bytes = field(repr=False)


def parse_header(payload: bytes) -> FrameHeader:
    """Check a payload's framing (length, magic, version, settings, CRC) and split off its body.
    Raises ValueError with the reason for a short, corrupted or foreign payload."""
    payload = bytes(payload)
    if len(payload) < HEADER.size:
        raise ValueError(f"short payload: {len(payload)} bytes, the header alone is {HEADER.size}")
    (magic, version, flags, compressor, basis_k, sequence, reference, vertex_total, garment_count, pose_values,
     pose_step, transl_step, coefficient_step, residual_step, basis_ratio, velocity, body_length,
     crc) = HEADER.unpack_from(payload)
    if magic != MAGIC:
        raise ValueError(f"not a {CODEC_NAME} payload (magic {magic!r}, expected {MAGIC!r})")
    if version != FORMAT_VERSION:
        raise ValueError(f"payload format version {version}, this decoder reads {FORMAT_VERSION}")
    if compressor >= len(COMPRESSORS):
        raise ValueError(f"unknown compressor index {compressor}")
    if pose_values != POSE_VALUES:
        raise ValueError(f"payload carries {pose_values} pose values, expected {POSE_VALUES}")
    steps = (pose_step, transl_step, coefficient_step, residual_step)
    if (not all(np.isfinite(step) and step > 0 for step in steps) or not 0.0 <= basis_ratio <= 1.0 or basis_k < 1
            or not 0.0 <= velocity <= 1.0):
        raise ValueError(f"invalid coding settings in the header: steps {steps}, basis {basis_ratio}/{basis_k}, "
                         f"velocity {velocity}")
    counts_end = HEADER.size + 4 * garment_count
    if len(payload) != counts_end + body_length:
        raise ValueError(f"payload is {len(payload)} bytes, its header announces {counts_end + body_length}")
    counts = tuple(int(n) for n in np.frombuffer(payload, "<u4", garment_count, HEADER.size))
    if sum(counts) != vertex_total:
        raise ValueError(f"garment vertex counts {counts} do not add up to {vertex_total}")
    body = payload[counts_end:]
    if zlib.crc32(body) != crc:
        raise ValueError("payload CRC mismatch: corrupted in transit")
    keyframe = bool(flags & KEYFRAME_FLAG)
    if keyframe and reference != sequence:
        raise ValueError(f"keyframe {sequence} refers to frame {reference}")
    return FrameHeader(keyframe, COMPRESSORS[compressor], sequence, reference, counts, pose_step, transl_step,
                       coefficient_step, residual_step, basis_ratio, basis_k, velocity, body)


@dataclass(frozen=True)
class EncodedFrame:
    """One coded frame: payload bytes, its sequence number, whether it is a keyframe."""

    payload: bytes
    sequence: int
    keyframe: bool


@dataclass(frozen=True)
class DecodedFrame:
    """One rebuilt frame: body (N, 3) and garments [(V_g, 3)] float32 m (avatar order), the
    decoded pose as SmplxParams, its sequence number and whether it was a keyframe."""

    sequence: int
    keyframe: bool
    params: SmplxParams
    body: np.ndarray
    garments: list[np.ndarray]


class _Reconstruction:
    """What both ends hold of one avatar's stream: the poser, the bases (per coding settings) and
    the previous frame's quantised pose and reconstructed deviation."""

    def __init__(self, avatar: Avatar):
        self.avatar = avatar
        self.poser = AvatarPoser(avatar)
        self.vertex_counts = tuple(len(garment.mesh.vertices) for garment in avatar.garments)
        self._bases: dict[tuple[float, int], list[DeviationBasis]] = {}
        self.sequence: int | None = None
        self.pose: np.ndarray | None = None
        self.deviation: np.ndarray | None = None
        self.change: np.ndarray | None = None

    def bases(self, ratio: float, k: int) -> list[DeviationBasis]:
        key = (float(ratio), int(k))
        if key not in self._bases:
            self._bases[key] = [DeviationBasis(garment.mesh.vertices, key[0], key[1])
                                for garment in self.avatar.garments]
        return self._bases[key]

    def pose_frame(self, pose: np.ndarray, pose_step: float, transl_step: float
                   ) -> tuple[SmplxParams, np.ndarray, np.ndarray]:
        """(params, body (N, 3), skinned garments (V, 3) float64) of quantised pose integers."""
        params = params_from_pose(pose[:-3] * np.float64(pose_step), pose[-3:] * np.float64(transl_step))
        body, skinned = self.poser.pose(params)
        stacked = np.concatenate(skinned).astype(np.float64) if skinned else np.zeros((0, 3))
        return params, body, stacked

    def split(self, garments: np.ndarray) -> list[np.ndarray]:
        return [part.astype(np.float32) for part in np.split(garments, np.cumsum(self.vertex_counts)[:-1])]

    def prediction(self, keyframe: bool, velocity: float) -> np.ndarray:
        """The deviation (V, 3) a frame is coded against: zero for a keyframe, else the previous
        frame's, extrapolated by `velocity` times its last change."""
        if keyframe:
            return np.zeros((sum(self.vertex_counts), 3))
        return self.deviation + velocity * self.change

    def remember(self, sequence: int | None, pose: np.ndarray | None, deviation: np.ndarray | None,
                 keyframe: bool = True) -> None:
        """Hold a decoded frame (sequence None: forget, wait for a keyframe)."""
        self.change = (np.zeros_like(deviation) if keyframe or deviation is None
                       else deviation - self.deviation)
        self.sequence, self.pose, self.deviation = sequence, pose, deviation


class StreamEncoder:
    """Codes one avatar's frames (the sender). Args: avatar (valid, fully skinned), config."""

    def __init__(self, avatar: Avatar, config: StreamConfig = StreamConfig()):
        self.config = config
        self._state = _Reconstruction(avatar)
        self._bases = self._state.bases(config.basis_ratio, config.basis_k)
        self._next_sequence = 0
        self._force_keyframe = True

    @property
    def avatar(self) -> Avatar:
        return self._state.avatar

    def force_keyframe(self) -> None:
        """Make the next frame a keyframe (e.g. a receiver joined)."""
        self._force_keyframe = True

    def encode(self, params: SmplxParams, garments: list[np.ndarray]) -> EncodedFrame:
        """Code one frame: the body's SMPL-X params and the animated garments [(V_g, 3)] m (avatar order).
        Raises ValueError for wrong shapes or non-finite values (the state is then unchanged)."""
        config, state = self.config, self._state
        if len(garments) != len(state.vertex_counts):
            raise ValueError(f"got {len(garments)} garments, the avatar has {len(state.vertex_counts)}")
        for index, (garment, count) in enumerate(zip(garments, state.vertex_counts)):
            if np.shape(garment) != (count, 3):
                raise ValueError(f"garment {index} has shape {np.shape(garment)}, expected ({count}, 3)")
        target = np.concatenate([np.asarray(g, np.float64) for g in garments]) if garments else np.zeros((0, 3))
        rotations, transl = pose_vector(params)
        if not (np.all(np.isfinite(target)) and np.all(np.isfinite(rotations)) and np.all(np.isfinite(transl))):
            raise ValueError("garments or pose contain NaN or inf")
        sequence = self._next_sequence
        keyframe = self._force_keyframe or not config.predict or sequence % config.keyframe_interval == 0
        pose = np.round(np.concatenate([rotations / config.pose_step_rad, transl / config.transl_step_m])
                        ).astype(np.int64)
        _, _, skinned = state.pose_frame(pose, config.pose_step_rad, config.transl_step_m)
        previous = state.prediction(keyframe, config.velocity)
        change = target - skinned - previous
        coefficients, fitted, start = [], np.zeros_like(change), 0
        for basis in self._bases:
            stop = start + basis.vertex_count
            quantised = np.round(basis.fit(change[start:stop]) / config.coefficient_step_m).astype(np.int64)
            fitted[start:stop] = basis.evaluate(quantised * config.coefficient_step_m)
            coefficients.append(quantised)
            start = stop
        missed = change - fitted
        residual = np.round(missed / config.residual_step_m).astype(np.int64)
        residual[np.einsum("ij,ij->i", missed, missed) < config.dead_zone_m ** 2] = 0
        coefficients = np.concatenate(coefficients) if coefficients else np.zeros((0, 3), np.int64)
        pose_code = pose if keyframe else pose - state.pose
        body = _pack_sections(pose_code, _planar(coefficients), _planar(residual))
        compressed = _compress(body, config.compressor, config.level)
        reference = sequence if keyframe else state.sequence
        header = HEADER.pack(MAGIC, FORMAT_VERSION, KEYFRAME_FLAG if keyframe else 0,
                             COMPRESSORS.index(config.compressor), config.basis_k, sequence, reference,
                             sum(state.vertex_counts), len(state.vertex_counts), POSE_VALUES, config.pose_step_rad,
                             config.transl_step_m, config.coefficient_step_m, config.residual_step_m,
                             config.basis_ratio, config.velocity, len(compressed), zlib.crc32(compressed))
        payload = header + np.asarray(state.vertex_counts, "<u4").tobytes() + compressed
        state.remember(sequence, pose, previous + fitted + residual * config.residual_step_m, keyframe)
        self._next_sequence = (sequence + 1) % 2**32
        self._force_keyframe = False
        return EncodedFrame(payload, sequence, keyframe)

    def reconstruction(self) -> np.ndarray:
        """The garments (V_total, 3) float64 m the receiver rebuilds from the last frame (for checks)."""
        _, _, skinned = self._state.pose_frame(self._state.pose, self.config.pose_step_rad, self.config.transl_step_m)
        return skinned + self._state.deviation


class StreamDecoder:
    """Rebuilds one avatar's frames (the receiver). Args: avatar (the sender's, id and version).

    `state` is 'waiting for keyframe' until a keyframe arrives and whenever a frame's reference is
    not the last decoded frame (a frame was lost or dropped), 'synced' otherwise.
    """

    WAITING = "waiting for keyframe"
    SYNCED = "synced"

    def __init__(self, avatar: Avatar):
        self._state = _Reconstruction(avatar)

    @property
    def avatar(self) -> Avatar:
        return self._state.avatar

    @property
    def state(self) -> str:
        return self.SYNCED if self._state.sequence is not None else self.WAITING

    @property
    def last_sequence(self) -> int | None:
        return self._state.sequence

    def decode(self, payload: bytes) -> DecodedFrame | None:
        """The frame of a payload; None (state: waiting for keyframe) for a frame predicted from one
        this decoder does not hold. Raises ValueError with the reason for a short, corrupted or
        mismatched payload (the state is then unchanged)."""
        header = parse_header(payload)
        state = self._state
        if header.garment_vertex_counts != state.vertex_counts:
            raise ValueError(f"payload garment vertex counts {header.garment_vertex_counts} differ from the "
                             f"avatar's {state.vertex_counts}")
        if not header.keyframe and header.reference != state.sequence:
            state.remember(None, None, None)
            return None
        bases = state.bases(header.basis_ratio, header.basis_k)
        counts = (POSE_VALUES, 3 * sum(basis.size for basis in bases), 3 * sum(state.vertex_counts))
        body = _decompress(header.body, header.compressor, _max_body_bytes(*counts))
        sections = _unpack_sections(body, *counts)
        pose = sections[0] if header.keyframe else state.pose + sections[0]
        coefficients, residual = _interleaved(sections[1]), _interleaved(sections[2])
        params, body_vertices, skinned = state.pose_frame(pose, header.pose_step_rad, header.transl_step_m)
        deviation = state.prediction(header.keyframe, header.velocity)
        start, first_coefficient = 0, 0
        for basis in bases:
            stop = start + basis.vertex_count
            deviation[start:stop] += basis.evaluate(
                coefficients[first_coefficient:first_coefficient + basis.size] * header.coefficient_step_m)
            start, first_coefficient = stop, first_coefficient + basis.size
        deviation += residual * np.float64(header.residual_step_m)
        state.remember(header.sequence, pose, deviation, header.keyframe)
        return DecodedFrame(header.sequence, header.keyframe, params, body_vertices, state.split(skinned + deviation))
