"""hsm_node's serving logic without ROS, shared by the node and the offline tools:

- pairing (:mod:`hsm_ros.messages.pairing`, low enough for the dataset readers): left and
  right images paired by stamp, each pair held until both camera infos are known, every queue
  bounded and every input given up told with its reason (:class:`StereoPairing`,
  :class:`StereoSynchronizer`, :class:`GivenUp`).
- :mod:`.statistics`: the counters, rates and loss reports the node's ``/diagnostics`` reads
  (:class:`Statistics`), on an injected clock.
- :mod:`.settings`: the node's settings and the one parameter table behind its ROS parameters,
  config/hsm.yaml and docs (:class:`NodeSettings`, :data:`SPECS`).
- :mod:`.server`: the serving loop (:class:`StereoServer`): pairing, one inference thread
  (:mod:`.worker`), the matchers by input scale under the anytime controller (:mod:`.matchers`,
  :class:`Workload`), each frame decoded and accounted for (:mod:`.frames`).

Tested without rclpy (``test/test_pairing.py``, ``test/test_server.py``). The names of
:mod:`.server`, :mod:`.matchers` and :mod:`.frames` load on first use.
"""

from ..lazy import lazy_exports
from ..messages.pairing import SIDES, GivenUp, InputPair, PairingSettings, Side, StereoPairing, StereoSynchronizer
from .settings import SPECS, NodeSettings
from .statistics import LIMITS, ExpiringText, HealthLimits, LossReport, RecentEvents, Statistics

_EXPORTS = {
    "FrameContext": "frames", "FrameOutput": "server", "FrameSink": "server", "Log": "server", "Matcher": "matchers",
    "NetworkMatcherFactory": "matchers", "StereoServer": "server", "Worker": "worker", "Workload": "matchers",
}

__all__ = [
    "LIMITS", "SIDES", "SPECS", "ExpiringText", "GivenUp", "HealthLimits", "InputPair", "LossReport", "NodeSettings",
    "PairingSettings", "RecentEvents", "Side", "StereoPairing", "StereoSynchronizer", "Statistics", *_EXPORTS,
]

__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
