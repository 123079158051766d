"""forestsim — a fast, vectorised 2D forest + LiDAR + drone simulator, PPO training,
evaluation, ONNX export and a software-in-the-loop world for flightd.

Importing the package registers ``forestsim/Forest-v0`` with Gymnasium (if installed)."""

__version__ = "0.1.0"

try:  # registration only needs gymnasium; the env module loads lazily on make()
    import gymnasium as _gym

    if "forestsim/Forest-v0" not in _gym.registry:
        _gym.register(id="forestsim/Forest-v0", entry_point="forestsim.learn.env:ForestEnv")
except ImportError:  # pragma: no cover - the drone install has no gymnasium
    pass
