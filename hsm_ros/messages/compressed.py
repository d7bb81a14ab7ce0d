"""sensor_msgs/CompressedImage <-> numpy, as image_transport's ``compressed`` plugin writes them
(on any ROS 2 Python message implementation; the message itself is built by
:meth:`~hsm_ros.messages.factory.MessageFactory.compressed_image`).

A compressed stream of the image topic ``T`` is published on ``T/compressed``. The message's
``format`` is ``"<encoding>; <codec> compressed <target>"``: ``encoding`` is the original
image's, ``codec`` is ``jpeg`` or ``png`` and ``target`` names the pixel layout inside the
stream (``bgr8`` for colour, ``mono8`` for mono jpeg, empty for mono png). Older publishers
write the bare codec (``"jpeg"``, ``"png"``). OpenCV encodes and decodes the streams.
"""

from __future__ import annotations

from typing import cast

import cv2
import numpy as np

from ..choices import ChannelOrder
from .convert import InputError, image_to_array
from .fields import CompressedImageMessage, ImageMessage

#: codec -> the extension cv2.imencode takes and the stream's first bytes
_CODECS = {"jpeg": (".jpg", b"\xff\xd8"), "png": (".png", b"\x89PNG\r\n\x1a\n")}
#: pixel layouts image_transport names as the target of a stream (empty: as decoded)
_TARGETS = ("", "bgr8", "bgra8", "bgr16", "bgra16", "rgb8", "rgba8", "rgb16", "rgba16", "mono8", "mono16")
#: encodings :func:`encode_compressed` takes -> channels
_ENCODE_ENCODINGS = {"rgb8": 3, "bgr8": 3, "mono8": 1}


def _parse_format(text: str) -> tuple[str, str]:
    """The codec and target of a format string: ``"rgb8; jpeg compressed bgr8"`` -> ``("jpeg",
    "bgr8")``, a bare ``"jpeg"`` or ``"png"`` -> ``(codec, "")``; InputError naming ``text`` for
    anything else."""
    stripped = text.strip()
    if stripped in _CODECS:
        return stripped, ""
    encoding, separator, rest = stripped.partition(";")
    words = rest.split()
    if (not separator or not encoding.strip() or len(words) not in (2, 3) or words[0] not in _CODECS
            or words[1] != "compressed" or (len(words) == 3 and words[2] not in _TARGETS)):
        raise InputError(f"unsupported CompressedImage format '{text}' (expected '<encoding>; jpeg|png compressed "
                         f"[target]' with target one of {', '.join(t for t in _TARGETS if t)}, or 'jpeg' / 'png')",
                         reason="encoding")
    return words[0], words[2] if len(words) == 3 else ""


def _declared_size(data: bytes, codec: str) -> tuple[int, int] | None:
    """Width and height from a PNG IHDR or a JPEG start-of-frame, read before decoding; None
    where the header is damaged."""
    if codec == "png":
        if len(data) < 24 or data[12:16] != b"IHDR":
            return None
        return int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
    position = 2
    while position + 9 <= len(data):
        if data[position] != 0xFF:
            return None
        marker = data[position + 1]
        if marker == 0xFF:  # fill byte
            position += 1
        elif 0xD0 <= marker <= 0xD7 or marker == 0x01:  # markers without a length
            position += 2
        elif 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):  # start of frame
            return int.from_bytes(data[position + 7:position + 9], "big"), int.from_bytes(
                data[position + 5:position + 7], "big")
        else:
            position += 2 + int.from_bytes(data[position + 2:position + 4], "big")
    return None


def decode_compressed(message: CompressedImageMessage, *, max_pixels: int | None = None) -> tuple[np.ndarray, ChannelOrder]:
    """A CompressedImage as uint8 ``(H, W)`` or ``(H, W, 3)`` and its channel order ("rgb" or
    "bgr"), the contract of :func:`hsm_ros.messages.convert.image_to_array`.

    Colour comes out in the stream's order: "bgr" (OpenCV's) unless the target says ``rgb``;
    an alpha channel is dropped; 16-bit streams keep their upper byte. InputError naming the
    format or size for empty or undecodable data, an unsupported format string, a stream that
    is not the format's codec, or more than ``max_pixels`` pixels (checked before decoding);
    its ``reason`` is "encoding" (the format string), "empty image", "image too large" or
    "compressed data" (bytes that are not a stream of the format's codec).
    """
    codec, target = _parse_format(message.format)
    data = bytes(message.data)
    if not data:
        raise InputError(f"CompressedImage '{message.format}' holds no data", reason="empty image")
    magic = _CODECS[codec][1]
    if not data.startswith(magic):
        raise InputError(f"CompressedImage '{message.format}' does not hold a {codec} stream "
                         f"(it starts with {data[:len(magic)]!r}, {len(data)} bytes)", reason="compressed data")
    size = _declared_size(data, codec)
    if size is None:
        raise InputError(f"CompressedImage '{message.format}': its {len(data)} bytes hold no {codec} image size",
                         reason="compressed data")
    width, height = size
    if width == 0 or height == 0:
        raise InputError(f"CompressedImage '{message.format}': empty image ({width}x{height})", reason="empty image")
    if max_pixels is not None and width * height > max_pixels:
        raise InputError(f"CompressedImage '{message.format}' of {width}x{height} = {width * height} pixels "
                         f"exceeds the limit of {max_pixels}", reason="image too large")
    pixels = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    if pixels is None:
        raise InputError(f"CompressedImage '{message.format}' ({width}x{height}): OpenCV cannot decode its "
                         f"{len(data)} bytes", reason="compressed data")
    if pixels.dtype == np.uint16:
        pixels = (np.asarray(pixels, dtype=np.uint16) >> 8).astype(np.uint8)
    if pixels.ndim == 3:
        pixels = pixels[:, :, 0] if pixels.shape[2] == 1 else pixels[:, :, :3]
    return np.ascontiguousarray(pixels), "rgb" if pixels.ndim == 2 or target.startswith("rgb") else "bgr"


def compress(array: np.ndarray, *, encoding: str, format: str = "jpeg", jpeg_quality: int = 95
             ) -> tuple[str, np.ndarray]:
    """A uint8 ``(H, W, 3)`` rgb8 / bgr8 or ``(H, W)`` mono8 array as image_transport's
    ``compressed`` plugin stores an Image of ``encoding``: colour as bgr8, ``format`` "jpeg" (at
    ``jpeg_quality``, 1-100) or "png" (lossless). Returns the message's format string (e.g. "rgb8;
    jpeg compressed bgr8") and the stream as a flat uint8 array; ValueError naming the offending
    value otherwise."""
    if format not in _CODECS:
        raise ValueError(f"compressed format must be one of {', '.join(_CODECS)}, got '{format}'")
    if encoding not in _ENCODE_ENCODINGS:
        raise ValueError(f"encoding must be one of {', '.join(_ENCODE_ENCODINGS)}, got '{encoding}'")
    if not 1 <= jpeg_quality <= 100:
        raise ValueError(f"jpeg quality must be in 1-100, got {jpeg_quality}")
    channels = _ENCODE_ENCODINGS[encoding]
    expected = "(H, W, 3)" if channels == 3 else "(H, W)"
    if (not isinstance(array, np.ndarray) or array.dtype != np.uint8 or array.ndim != (3 if channels == 3 else 2)
            or (channels == 3 and array.shape[2] != 3) or array.size == 0):
        found = f"{array.dtype} {array.shape}" if isinstance(array, np.ndarray) else type(array).__name__
        raise ValueError(f"{encoding} needs a non-empty uint8 {expected} array, got {found}")
    pixels = array[:, :, ::-1] if encoding == "rgb8" else array
    extension = _CODECS[format][0]
    parameters = [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality] if format == "jpeg" else []
    written, data = cv2.imencode(extension, np.ascontiguousarray(pixels), parameters)
    if not written:
        raise ValueError(f"OpenCV could not encode a {encoding} {array.shape} array as {format}")
    target = "bgr8" if channels == 3 else ("mono8" if format == "jpeg" else "")
    return f"{encoding}; {format} compressed {target}", data.reshape(-1)


def decode_image(message: ImageMessage | CompressedImageMessage, *,
                 max_pixels: int | None = None) -> tuple[np.ndarray, ChannelOrder]:
    """Pixels and channel order of a raw Image or an image_transport CompressedImage (told apart
    by CompressedImage's ``format`` field; the contract of :func:`hsm_ros.messages.convert.image_to_array`)."""
    if hasattr(message, "format"):
        return decode_compressed(cast(CompressedImageMessage, message), max_pixels=max_pixels)
    return image_to_array(message, max_pixels=max_pixels)
