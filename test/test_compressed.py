"""CompressedImage codec: round trips through rclpy serialisation, image_transport's format
strings, the streams other publishers write, and the errors for bad inputs."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import CompressedImage

from hsm_ros.datasets.synthetic import textured_pair
from hsm_ros.messages import InputError, as_rgb, decode_compressed
from hsm_ros.ros.convert import encode_compressed, stamped_header
from hsm_ros.topics import compressed

HEIGHT, WIDTH = 48, 80
#: JPEG at quality 95 on the synthetic texture, mean absolute error in grey levels: luma keeps
#: full resolution; colour channels carry OpenCV's (and image_transport's) 4:2:0 chroma subsampling.
JPEG_LUMA_ERROR, JPEG_CHANNEL_ERROR = 1.5, 8.0


def _texture() -> np.ndarray:
    return textured_pair(HEIGHT, WIDTH, shift=0, seed=3)[0]


def _luma(rgb: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY).astype(np.float32)


def _over_the_wire(message: CompressedImage) -> CompressedImage:
    return deserialize_message(serialize_message(message), CompressedImage)


def _encoded(pixels: np.ndarray, extension: str) -> bytes:
    written, data = cv2.imencode(extension, pixels)
    assert written
    return data.tobytes()


def test_topic_is_image_transports():
    assert compressed("/left/image_rect") == "/left/image_rect/compressed"


@pytest.mark.parametrize("encoding, format_string", [("rgb8", "rgb8; png compressed bgr8"),
                                                     ("bgr8", "bgr8; png compressed bgr8"),
                                                     ("mono8", "mono8; png compressed ")])
def test_png_round_trip_is_exact(encoding, format_string):
    rgb = _texture()
    array = rgb[:, :, 0] if encoding == "mono8" else (rgb[:, :, ::-1] if encoding == "bgr8" else rgb)
    header = stamped_header(1_700_000_000_123_456_789, "camera_left")
    message = _over_the_wire(encode_compressed(array, encoding=encoding, header=header, format="png"))
    assert message.format == format_string and message.header == header
    pixels, order = decode_compressed(message)
    assert pixels.dtype == np.uint8 and pixels.shape == array.shape
    expected = as_rgb(array, "bgr" if encoding == "bgr8" else "rgb")
    np.testing.assert_array_equal(as_rgb(pixels, order), expected)


@pytest.mark.parametrize("encoding, format_string", [("rgb8", "rgb8; jpeg compressed bgr8"),
                                                     ("bgr8", "bgr8; jpeg compressed bgr8"),
                                                     ("mono8", "mono8; jpeg compressed mono8")])
def test_jpeg_round_trip_is_close(encoding, format_string):
    rgb = _texture()
    array = rgb[:, :, 0] if encoding == "mono8" else (rgb[:, :, ::-1] if encoding == "bgr8" else rgb)
    message = _over_the_wire(encode_compressed(array, encoding=encoding, header=stamped_header(7)))
    assert message.format == format_string
    pixels, order = decode_compressed(message)
    assert pixels.dtype == np.uint8 and pixels.shape == array.shape
    expected, decoded = as_rgb(array, "bgr" if encoding == "bgr8" else "rgb"), as_rgb(pixels, order)
    channel_error = np.abs(decoded.astype(np.float32) - expected).mean()
    luma_error = np.abs(_luma(decoded) - _luma(expected)).mean()
    assert luma_error < JPEG_LUMA_ERROR and channel_error < JPEG_CHANNEL_ERROR, (luma_error, channel_error)
    low = _over_the_wire(encode_compressed(array, encoding=encoding, header=stamped_header(7), jpeg_quality=10))
    assert len(low.data) < len(message.data)  # the quality reaches the encoder


def test_streams_other_publishers_write():
    rgb = _texture()
    bgr = np.ascontiguousarray(rgb[:, :, ::-1])
    for legacy in ("jpeg", "png"):  # the bare codec: OpenCV's BGR
        pixels, order = decode_compressed(CompressedImage(format=legacy, data=_encoded(bgr, ".png")
                                                          if legacy == "png" else _encoded(bgr, ".jpg")))
        assert order == "bgr" and pixels.shape == rgb.shape
    # A stream that says it holds rgb: the channels come out in that order.
    pixels, order = decode_compressed(CompressedImage(format="bgr8; png compressed rgb8", data=_encoded(rgb, ".png")))
    assert order == "rgb"
    np.testing.assert_array_equal(pixels, rgb)
    # 16-bit png (image_transport's mono16 / rgb16): the upper byte, as image_to_array keeps for mono16.
    deep = rgb[:, :, 0].astype(np.uint16) * 256 + 255
    pixels, order = decode_compressed(CompressedImage(format="mono16; png compressed ", data=_encoded(deep, ".png")))
    assert pixels.dtype == np.uint8 and order == "rgb"
    np.testing.assert_array_equal(pixels, rgb[:, :, 0])
    pixels, order = decode_compressed(CompressedImage(format="rgb16; png compressed bgr16",
                                                      data=_encoded(bgr.astype(np.uint16) * 256, ".png")))
    np.testing.assert_array_equal(as_rgb(pixels, order), rgb)
    # bgra8 png: the alpha channel is dropped.
    bgra = np.concatenate([bgr, np.full((HEIGHT, WIDTH, 1), 255, np.uint8)], axis=2)
    pixels, order = decode_compressed(CompressedImage(format="bgra8; png compressed bgra8",
                                                      data=_encoded(bgra, ".png")))
    np.testing.assert_array_equal(as_rgb(pixels, order), rgb)


def test_max_pixels_is_checked_before_decoding():
    for codec in ("png", "jpeg"):
        message = encode_compressed(_texture(), encoding="rgb8", header=stamped_header(0), format=codec)
        assert decode_compressed(message, max_pixels=HEIGHT * WIDTH)[0].shape == (HEIGHT, WIDTH, 3)
        with pytest.raises(InputError, match=f"'rgb8; {codec} compressed bgr8' of {WIDTH}x{HEIGHT} = "
                                             f"{WIDTH * HEIGHT} pixels exceeds the limit of {WIDTH * HEIGHT - 1}"
                           ) as caught:
            decode_compressed(message, max_pixels=WIDTH * HEIGHT - 1)
        assert caught.value.reason == "image too large"


@pytest.mark.parametrize("format_string", ["32FC1; compressedDepth png", "rgb8; tiff compressed ",
                                           "rgb8; jpeg compressed xyz8", "rgb8; jpeg", "; png compressed bgr8",
                                           "h264", ""])
def test_unsupported_format_strings(format_string):
    data = _encoded(_texture(), ".png")
    with pytest.raises(InputError, match=f"unsupported CompressedImage format '{format_string}'") as caught:
        decode_compressed(CompressedImage(format=format_string, data=data))
    assert caught.value.reason == "encoding"


def _bad_data() -> dict[str, tuple[CompressedImage, str, str]]:
    """case -> (message, the error's text, its reason)"""
    png = bytes(encode_compressed(_texture(), encoding="rgb8", header=stamped_header(0), format="png").data)
    empty_png = png[:16] + bytes(8) + png[24:]  # IHDR says 0x0
    return {
        "no data": (CompressedImage(format="rgb8; png compressed bgr8"), "'rgb8; png compressed bgr8' holds no data",
                    "empty image"),
        "png labelled jpeg": (CompressedImage(format="rgb8; jpeg compressed bgr8", data=png),
                              r"'rgb8; jpeg compressed bgr8' does not hold a jpeg stream \(it starts with "
                              r"b'\\x89P", "compressed data"),
        "truncated": (CompressedImage(format="rgb8; png compressed bgr8", data=png[: len(png) // 2]),
                      f"'rgb8; png compressed bgr8' \\({WIDTH}x{HEIGHT}\\): OpenCV cannot decode its "
                      f"{len(png) // 2} bytes", "compressed data"),
        "no frame header": (CompressedImage(format="jpeg", data=b"\xff\xd8" + bytes(20)),
                            "'jpeg': its 22 bytes hold no jpeg image size", "compressed data"),
        "0x0": (CompressedImage(format="png", data=empty_png), r"'png': empty image \(0x0\)", "empty image"),
    }


@pytest.mark.parametrize("case", list(_bad_data()))
def test_bad_data(case):
    message, text, reason = _bad_data()[case]
    with pytest.raises(InputError, match=text) as caught:
        decode_compressed(message)
    assert caught.value.reason == reason


def test_bad_encode_arguments():
    header, rgb = stamped_header(0), _texture()
    with pytest.raises(ValueError, match="compressed format must be one of jpeg, png, got 'gif'"):
        encode_compressed(rgb, encoding="rgb8", header=header, format="gif")
    with pytest.raises(ValueError, match="encoding must be one of rgb8, bgr8, mono8, got 'rgba8'"):
        encode_compressed(rgb, encoding="rgba8", header=header)
    with pytest.raises(ValueError, match="jpeg quality must be in 1-100, got 0"):
        encode_compressed(rgb, encoding="rgb8", header=header, jpeg_quality=0)
    with pytest.raises(ValueError, match=r"mono8 needs a non-empty uint8 \(H, W\) array, got uint8 \(48, 80, 3\)"):
        encode_compressed(rgb, encoding="mono8", header=header)
    with pytest.raises(ValueError, match=r"rgb8 needs a non-empty uint8 \(H, W, 3\) array, got float32"):
        encode_compressed(rgb.astype(np.float32), encoding="rgb8", header=header)
