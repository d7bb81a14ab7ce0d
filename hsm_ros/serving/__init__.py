"""The serving logic that needs no ROS, shared by ``hsm_node`` and the offline tools:

- :mod:`.pairing`: left and right images paired by stamp, each pair held until both camera
  infos are known, every queue bounded and every input given up told with its reason
  (:class:`StereoPairing`, :class:`StereoSynchronizer`, :class:`GivenUp`).
- :mod:`.statistics`: the counters, rates and loss reports the node's ``/diagnostics`` reads
  (:class:`Statistics`), on an injected clock.

Tested without rclpy (``test/test_pairing.py``, ``test/test_statistics.py``).
"""

from .pairing import SIDES, GivenUp, InputPair, PairingSettings, Side, StereoPairing, StereoSynchronizer
from .statistics import LIMITS, ExpiringText, HealthLimits, LossReport, RecentEvents, Statistics

__all__ = [
    "LIMITS", "SIDES", "ExpiringText", "GivenUp", "HealthLimits", "InputPair", "LossReport", "PairingSettings",
    "RecentEvents", "Side", "StereoPairing", "StereoSynchronizer", "Statistics",
]
