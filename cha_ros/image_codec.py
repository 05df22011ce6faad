"""JPEG for camera images: sensor_msgs/Image <-> sensor_msgs/CompressedImage (OpenCV), as the
recorder writes them (`<topic>/compressed`), the bag player replays them and the viewer logs them."""
from __future__ import annotations

import cv2
import numpy as np
from sensor_msgs.msg import CompressedImage, Image

from cha_ros.conversions import array_to_image, image_to_array

COMPRESSED_SUFFIX = "/compressed"
COMPRESSED_TYPE = "sensor_msgs/msg/CompressedImage"
RAW_TYPE = "sensor_msgs/msg/Image"


def encode_jpeg(pixels: np.ndarray, quality: int) -> bytes:
    """JPEG bytes of an (H, W, 3) uint8 RGB image; quality 1..100."""
    if not 1 <= quality <= 100:
        raise ValueError(f"JPEG quality must be in 1..100, got {quality}")
    ok, encoded = cv2.imencode(".jpg", cv2.cvtColor(pixels, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise ValueError(f"JPEG encoding of a {pixels.shape} image failed")
    return encoded.tobytes()


def decode_jpeg(data: bytes) -> np.ndarray:
    """(H, W, 3) uint8 RGB image from JPEG (or PNG) bytes."""
    pixels = cv2.imdecode(np.frombuffer(bytes(data), np.uint8), cv2.IMREAD_COLOR)
    if pixels is None:
        raise ValueError(f"{len(data)} bytes are no decodable image")
    return cv2.cvtColor(pixels, cv2.COLOR_BGR2RGB)


def compress_image(msg: Image, quality: int) -> CompressedImage:
    """CompressedImage (format 'rgb8; jpeg compressed bgr8', image_transport's naming) with msg's header."""
    compressed = CompressedImage(format="rgb8; jpeg compressed bgr8")
    compressed.header = msg.header
    compressed.data = encode_jpeg(image_to_array(msg), quality)
    return compressed


def decompress_image(msg: CompressedImage) -> Image:
    """rgb8 Image with msg's header from a JPEG/PNG CompressedImage."""
    image = array_to_image(decode_jpeg(msg.data))
    image.header = msg.header
    return image
