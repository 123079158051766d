"""flightd — the onboard daemon: LiDAR → perception → ONNX policy → safety → PX4 (MAVSDK).

This package must never import ``forestsim`` (the simulator is not on the drone)."""

__version__ = "0.1.0"
