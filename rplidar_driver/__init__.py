"""rplidar_driver — a sans-IO RPLIDAR A2 protocol core with blocking and asyncio transports,
a device emulator, and capture/replay.

Layers (each usable alone):

* :mod:`~rplidar_driver.protocol` — request bytes, descriptors, reply bodies.
* :mod:`~rplidar_driver.decode` — vectorised streaming decoders for 0x81/0x82/0x83/0x84/0x85
  that resynchronise like Slamtec's SDK and never raise on garbage.
* :mod:`~rplidar_driver.core` — :class:`LidarProtocol`, the h11-style state machine
  (bytes in, events out, no I/O).
* :mod:`~rplidar_driver.sync` / :mod:`~rplidar_driver.aio` — :class:`Lidar` (pyserial) and
  :class:`AsyncLidar` (pyserial-asyncio-fast), thin port I/O under the one session logic of
  :mod:`~rplidar_driver.link` and the sequences of :mod:`~rplidar_driver.session`.
* :mod:`~rplidar_driver.emulator` — a fake A2 on a pty; :mod:`~rplidar_driver.capture` —
  raw-byte capture files and replay.

Angle convention: :class:`Scan` angles are the sensor's own — degrees **clockwise** seen
from above from the sensor's 0° mark (opposite the cable), in [0, 360); distance 0.0 marks
an invalid sample. ``Scan.ccw_angles_deg()`` gives ``(-angle) mod 360``; mounting yaw and
upside-down mounting are applied by ``flightd.frames.lidar_cw_to_body_ccw_deg``.
"""

from .aio import AsyncLidar
from .core import LidarProtocol
from .decode import DecoderStats, NodeBatch
from .errors import LidarDisconnected, RPLidarError
from .protocol import DeviceInfo, Health, ScanMode
from .scan import Scan
from .sync import Lidar

__version__ = "0.1.0"

__all__ = ["AsyncLidar", "DecoderStats", "DeviceInfo", "Health", "Lidar", "LidarDisconnected",
           "LidarProtocol", "NodeBatch", "RPLidarError", "Scan", "ScanMode", "__version__"]
