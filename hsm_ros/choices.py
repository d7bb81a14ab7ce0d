"""The matcher's defaults and named choices that command lines and node parameters offer before
any network is built: no torch here, so that ``--help`` and the ROS parameter table load fast.
:class:`hsm_ros.StereoMatcher`, ``hsm_disparity`` and ``hsm_node``'s parameters all take their
defaults from here."""

from typing import Literal

#: The colour order of a three-channel image: how the matcher is told what it gets.
ChannelOrder = Literal["rgb", "bgr"]

#: The search range (input pixels) of the library, ``hsm_disparity`` and ``hsm_node`` when none is
#: given: one the shipped weights are validated at (see docs/accuracy.md).
DEFAULT_MAX_DISPARITY = 256
#: The input scale (1 = the images as they come).
DEFAULT_SCALE = 1.0
#: The confidence below which a pixel is invalid (0 keeps every pixel).
DEFAULT_CONFIDENCE_THRESHOLD = 0.0
#: The torch device the network runs on.
DEFAULT_DEVICE = "cpu"
#: The network precision (one of :data:`hsm_ros.inference.precision.PRECISIONS`; "auto" picks per device).
DEFAULT_PRECISION = "auto"

#: How torch runs the network: "fast" = :func:`hsm_ros.model.optimise_for_inference` (batch norm
#: folded, oneDNN 3D convolutions, channels-last on the CPU); "eager" = the network as trained.
TORCH_BACKENDS = ("fast", "eager")
#: The backend the network runs on by default.
DEFAULT_BACKEND = "fast"
#: Backends that run the graphs ``hsm_export`` wrote (the matcher's ``exported`` directory) instead
#: of the torch network: "onnxruntime" in ONNX Runtime and "openvino" in OpenVINO, on the CPU in
#: fp32; "tensorrt" as TensorRT engines (ONNX Runtime's TensorRT provider) on a CUDA GPU, fp16 by default.
EXPORTED_BACKENDS = ("onnxruntime", "openvino", "tensorrt")
#: The fastest backend measured for the device, precision and exported stages at hand
#: (:func:`hsm_ros.inference.backends.resolve_backend`).
AUTO_BACKEND = "auto"
#: The backends that read the ``exported`` directory (fast and eager do not).
EXPORTED_READERS = (*EXPORTED_BACKENDS, AUTO_BACKEND)
#: Every backend the matcher, ``hsm_disparity``, ``hsm_eval`` and ``hsm_node`` take.
MATCHER_BACKENDS = (*TORCH_BACKENDS, *EXPORTED_BACKENDS, AUTO_BACKEND)
