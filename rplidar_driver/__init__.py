"""rplidar_driver — a sans-IO RPLIDAR A2 protocol core with blocking and asyncio transports,
a device emulator, and capture/replay."""

__version__ = "0.1.0"
