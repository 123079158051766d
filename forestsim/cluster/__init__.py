"""Scaling out on Ray: evaluation shards as Ray tasks (:mod:`.shards`) and training sweeps
on Ray Tune (:mod:`.sweep`). Ray is the optional ``[cluster]`` extra; nothing else in
forestsim imports it.

:func:`connect` starts a local Ray on demand — bound to 127.0.0.1, no dashboard — or joins
a running cluster (``auto`` or an address), shipping this checkout's three packages to its
workers (``runtime_env.py_modules``) so every node runs the driver's code.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

# what ``pip install`` names in the one-line message when Ray is missing
EXTRA = "flightd[cluster]"
PACKAGES = ("rplidar_driver", "flightd", "forestsim")
_SINGLE_MACHINE = "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"  # read by Ray's processes as they start


def require_ray(tune: bool = False) -> Any:
    """The ``ray`` module; a ``ModuleNotFoundError`` named ``ray`` when it (or Tune) is
    missing, which the CLI turns into one line naming the extra."""
    try:
        import ray

        if tune:
            import ray.tune
    except ImportError:
        raise ModuleNotFoundError(f"Ray{' Tune' if tune else ''} is not installed",
                                  name="ray") from None
    return ray


def runtime_env() -> dict[str, Any]:
    """What a cluster's workers receive: the source of the three packages (their
    dependencies must be installed on the nodes, e.g. ``pip install 'flightd[sim,cluster]'``)."""
    root = Path(__file__).resolve().parents[2]
    return {"py_modules": [str(root / p) for p in PACKAGES],
            "excludes": ["__pycache__", "*.pyc"]}


def connect(address: str | None = None, num_cpus: int | None = None) -> Any:
    """Ray, initialised once per process: ``address`` None starts a local head on loopback
    with ``num_cpus`` workers (default: all cores); ``"auto"`` or ``HOST:PORT`` or
    ``ray://HOST:PORT`` joins that cluster."""
    ray = require_ray()
    if ray.is_initialized():
        return ray
    if address is None:
        # a local head reports nothing anywhere and listens on loopback only: Ray's
        # single-machine mode (its default off Linux) binds every process to 127.0.0.1
        os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
        os.environ[_SINGLE_MACHINE] = "0"
        from ray._private import ray_constants

        ray_constants.ENABLE_RAY_CLUSTER = False
        ray.init(num_cpus=num_cpus, include_dashboard=False, _node_ip_address="127.0.0.1",
                 configure_logging=False, log_to_driver=False)
    else:
        try:
            ray.init(address=address, runtime_env=runtime_env(), include_dashboard=False,
                     configure_logging=False, log_to_driver=False)
        except (ConnectionError, RuntimeError) as e:
            first = (str(e).strip().splitlines() or [type(e).__name__])[0]
            raise ValueError(f"--ray {address}: no Ray cluster there ({first})") from None
    return ray
