"""forestsim — a fast, vectorised 2D forest + LiDAR + drone simulator, PPO training,
evaluation, ONNX export and a software-in-the-loop world for flightd."""

__version__ = "0.1.0"
