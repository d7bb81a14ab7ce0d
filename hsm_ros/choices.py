"""The matcher's defaults and named choices that command lines and node parameters offer before
any network is built: no torch here, so that ``--help`` and the ROS parameter table load fast."""

#: The search range (input pixels) of the library, ``hsm_disparity`` and ``hsm_node`` when none is
#: given: one the shipped weights are validated at (see docs/accuracy.md).
DEFAULT_MAX_DISPARITY = 256

#: How the network is run: "fast" = :func:`hsm_ros.model.optimise_for_inference` (batch norm
#: folded, oneDNN 3D convolutions, channels-last on the CPU); "eager" = the network as trained.
BACKENDS = ("fast", "eager")
