"""The compact avatar stream codec: error bounds from the quantisation steps, keyframes and
resynchronisation, and clean ValueErrors for short, corrupted or foreign payloads."""
from __future__ import annotations

import struct
import zlib

import numpy as np
import pytest

from helpers import REPO, walking_motion
from cha_core.avatar import load_avatar
from cha_core.drive.poser import AvatarPoser
from cha_core.config import config_from_dict
from cha_core.stream import StreamConfig, StreamDecoder, StreamEncoder, parse_header
from cha_core.stream.codec import HEADER, POSE_VALUES, _compress, _max_body_bytes, _unpack_sections

FRAMES = 10


@pytest.fixture(scope="module")
def avatar():
    return load_avatar(REPO / "bags" / "demo_avatar.npz")


@pytest.fixture(scope="module")
def motion(avatar):
    return walking_motion(avatar, FRAMES)


def _errors(decoded, garments) -> np.ndarray:
    return np.linalg.norm(np.concatenate(decoded.garments) - np.concatenate(garments), axis=1)


def test_error_within_the_bound_of_the_steps(avatar, motion):
    """Without a dead zone each coordinate is within residual_step / 2; with one each vertex within
    the dead zone; the body within what the pose steps allow."""
    poser = AvatarPoser(avatar)
    for config in (StreamConfig(dead_zone_m=0.0, residual_step_m=4e-3), StreamConfig()):
        encoder, decoder = StreamEncoder(avatar, config), StreamDecoder(avatar)
        for params, garments in motion:
            decoded = decoder.decode(encoder.encode(params, garments).payload)
            error = np.abs(np.concatenate(decoded.garments) - np.concatenate(garments))
            assert np.linalg.norm(error, axis=1).max() <= config.error_bound_m + 1e-6
            if config.dead_zone_m == 0.0:
                assert error.max() <= 0.5 * config.residual_step_m + 1e-6
            np.testing.assert_allclose(np.concatenate(decoded.garments), encoder.reconstruction(), atol=1e-6)
            body, _ = poser.pose(params)
            assert np.linalg.norm(decoded.body - body, axis=1).max() < 1e-3  # 1e-4 rad steps, ~1 m limbs
            np.testing.assert_allclose(decoded.params.transl, params.transl, atol=0.5 * config.transl_step_m + 1e-7)
    assert config.error_bound_m == pytest.approx(4.5e-3)


def test_predicted_frames_are_smaller_than_keyframes(avatar, motion):
    encoder = StreamEncoder(avatar, StreamConfig(keyframe_interval=4))
    frames = [encoder.encode(params, garments) for params, garments in motion]
    assert [frame.keyframe for frame in frames] == [index % 4 == 0 for index in range(FRAMES)]
    assert [frame.sequence for frame in frames] == list(range(FRAMES))
    keyframe_bytes = np.mean([len(f.payload) for f in frames if f.keyframe])
    predicted_bytes = np.mean([len(f.payload) for f in frames if not f.keyframe])
    assert predicted_bytes < 0.8 * keyframe_bytes
    # far below the raw float32 garments (12 bytes per vertex)
    assert keyframe_bytes < 0.25 * 12 * sum(len(g.mesh.vertices) for g in avatar.garments)


def test_resync_after_a_dropped_frame_and_for_a_late_receiver(avatar, motion):
    config = StreamConfig(keyframe_interval=4)
    encoder = StreamEncoder(avatar, config)
    payloads = [encoder.encode(params, garments).payload for params, garments in motion]
    decoder, late = StreamDecoder(avatar), StreamDecoder(avatar)
    results = []
    for index, payload in enumerate(payloads):
        if index == 2:
            continue  # lost in transit
        results.append((index, decoder.decode(payload), decoder.state))
    assert [(index, frame is None, state) for index, frame, state in results[:4]] == [
        (0, False, "synced"), (1, False, "synced"), (3, True, "waiting for keyframe"), (4, False, "synced")]
    for index, frame, _ in results[3:]:
        assert frame.sequence == index
        assert _errors(frame, motion[index][1]).max() <= config.error_bound_m + 1e-6
    assert late.decode(payloads[5]) is None and late.state == "waiting for keyframe"
    assert late.decode(payloads[6]) is None
    frame = late.decode(payloads[8])
    assert frame.keyframe and late.state == "synced"
    assert _errors(late.decode(payloads[9]), motion[9][1]).max() <= config.error_bound_m + 1e-6


@pytest.mark.parametrize("compressor", ["zstd", "lzma", "zlib"])
def test_compressors_rebuild_the_same_frames(avatar, motion, compressor):
    reference = StreamEncoder(avatar, StreamConfig())
    encoder, decoder = StreamEncoder(avatar, StreamConfig(compressor=compressor, level=6)), StreamDecoder(avatar)
    for params, garments in motion[:3]:
        reference.encode(params, garments)
        payload = encoder.encode(params, garments).payload
        assert parse_header(payload).compressor == compressor
        frame = decoder.decode(payload)
        np.testing.assert_array_equal(np.concatenate(frame.garments), reference.reconstruction().astype(np.float32))


def _valid_stream(avatar, motion):
    encoder = StreamEncoder(avatar, StreamConfig())
    return [encoder.encode(params, garments).payload for params, garments in motion[:3]]


def test_bad_payloads_raise_value_error_and_keep_the_state(avatar, motion):
    payloads = _valid_stream(avatar, motion)
    decoder = StreamDecoder(avatar)
    decoder.decode(payloads[0])
    flipped = bytearray(payloads[1])
    flipped[-5] ^= 0x40
    with_wrong_version = bytearray(payloads[1])
    with_wrong_version[4] = 9
    cases = {
        b"": "short payload: 0 bytes",
        payloads[1][:30]: "short payload",
        payloads[1][:-1]: "its header announces",
        payloads[1] + b"\0": "its header announces",
        bytes(flipped): "CRC mismatch",
        b"XXXX" + payloads[1][4:]: "magic",
        bytes(with_wrong_version): "format version 9",
    }
    for payload, reason in cases.items():
        with pytest.raises(ValueError, match=reason):
            decoder.decode(payload)
    assert decoder.state == "synced"
    assert decoder.decode(payloads[1]).sequence == 1  # the stream goes on after the bad ones


def _with_body(payload: bytes, body: bytes) -> bytes:
    """payload with its compressed body replaced (zstd) and the header's length and CRC fixed."""
    fields = list(HEADER.unpack_from(payload))
    compressed = _compress(body, "zstd", 3)
    fields[-2], fields[-1] = len(compressed), zlib.crc32(compressed)
    counts_end = HEADER.size + 4 * fields[8]
    return HEADER.pack(*fields) + payload[HEADER.size:counts_end] + compressed


def test_well_framed_but_inconsistent_bodies_raise_value_error(avatar, motion):
    payloads = _valid_stream(avatar, motion)
    decoder = StreamDecoder(avatar)
    vertices = sum(len(g.mesh.vertices) for g in avatar.garments)
    too_many = bytes([1, 1, 1]) + struct.pack("<II", 3 * vertices + 1, 0)
    cases = {
        b"\x07\x01\x01": "no valid section header",
        too_many: "residual entries",
        bytes([1, 1, 1]) + struct.pack("<II", 0, 0) + bytes(10): "sections need",
        b"not compressed at all": "no valid section header",
    }
    for body, reason in cases.items():
        with pytest.raises(ValueError, match=reason):
            decoder.decode(_with_body(payloads[0], body))
    garbage = bytearray(payloads[0])
    garbage[HEADER.size + 4 * len(avatar.garments):] = bytes(len(garbage) - HEADER.size - 4 * len(avatar.garments))
    fields = list(HEADER.unpack_from(garbage))
    fields[-1] = zlib.crc32(bytes(garbage[HEADER.size + 4 * len(avatar.garments):]))
    with pytest.raises(ValueError, match="does not decompress"):
        decoder.decode(HEADER.pack(*fields) + bytes(garbage[HEADER.size:]))
    with pytest.raises(ValueError, match="beyond"):
        # one residual entry, its gap pointing past the last coordinate (a 255 escape)
        _unpack_sections(bytes([1, 1, 1]) + struct.pack("<II", 1, 1) + bytes(POSE_VALUES) + bytes(0)
                         + bytes([255]) + struct.pack("<I", 3 * vertices) + bytes([1]), POSE_VALUES, 0, 3 * vertices)
    assert _max_body_bytes(POSE_VALUES, 0, 3) > 11
    assert decoder.state == "waiting for keyframe"
    assert decoder.decode(payloads[0]).keyframe


def test_foreign_avatar_and_bad_frames_are_refused(avatar, motion):
    payloads = _valid_stream(avatar, motion)
    other = load_avatar(REPO / "bags" / "demo_avatar.npz")
    other.garments = other.garments[:1]
    with pytest.raises(ValueError, match="garment vertex counts"):
        StreamDecoder(other).decode(payloads[0])
    encoder = StreamEncoder(avatar)
    params, garments = motion[0]
    with pytest.raises(ValueError, match="got 1 garments"):
        encoder.encode(params, garments[:1])
    with pytest.raises(ValueError, match="has shape"):
        encoder.encode(params, [garments[0][:-1], garments[1]])
    with pytest.raises(ValueError, match="NaN"):
        encoder.encode(params, [np.full_like(garments[0], np.nan), garments[1]])
    assert encoder.encode(params, garments).sequence == 0  # the refused frames used no sequence number


@pytest.mark.parametrize("settings, reason", [
    ({"residual_step_m": 0.0}, "residual_step_m"), ({"basis_ratio": 1.5}, "basis_ratio"),
    ({"keyframe_interval": 0}, "keyframe_interval"), ({"compressor": "brotli"}, "compressor"),
    ({"dead_zone_m": -1.0}, "dead_zone_m"), ({"velocity": 2.0}, "velocity"), ({"colour": 1}, "unknown")])
def test_config_is_checked(settings, reason):
    with pytest.raises(ValueError, match=reason):
        config_from_dict(StreamConfig, settings)
