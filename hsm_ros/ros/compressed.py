"""image_transport's compressed images at the ROS edge: :mod:`hsm_ros.messages.compressed`'s
decoders, and the encoder bound to rclpy's CompressedImage."""

from __future__ import annotations

from ..messages.compressed import decode_compressed, decode_image
from ..topics import COMPRESSED_SUFFIX
from .convert import encode_compressed

__all__ = ["COMPRESSED_SUFFIX", "decode_compressed", "decode_image", "encode_compressed"]
