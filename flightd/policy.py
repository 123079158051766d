"""The ONNX policy at run time: load, check its contract, infer, guard the output.

A policy trained for another sensor or vehicle still *runs*, it just flies badly, so its
contract (:mod:`flightd.contract`) is checked against the config at start-up; at run time
a non-finite output raises :class:`PolicyFailure` (the daemon hovers, then holds), so a NaN
never becomes a velocity. One onnxruntime thread: the model is tiny, and on the Jetson the
other cores belong to the driver and MAVSDK.
"""

from __future__ import annotations

import time
from collections import deque
from pathlib import Path

import numpy as np

from flightd.contract import ContractError, PolicyContract
from flightd.perception import PerceptionConfig


class PolicyError(ValueError):
    """The policy file cannot be used (unreadable, not ONNX, wrong inputs, bad contract)."""


class PolicyFailure(RuntimeError):
    """An inference failed or produced a non-finite action. The daemon hovers, then holds."""


class Policy:
    """An onnxruntime session plus its contract. ``act(obs)`` → body FLU velocity (m/s)."""

    def __init__(self, path: str | Path, perception: PerceptionConfig | None = None, *,
                 max_speed_m_s: float | None = None, scan_rate_hz: float | None = None,
                 max_acc_m_s2: float | None = None, timing_window: int = 1000) -> None:
        import onnxruntime as ort  # heavy; imported only when a policy is loaded

        self.path = Path(path)
        if not self.path.is_file():
            raise PolicyError(f"{self.path}: policy file not found")
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = 1
        opts.inter_op_num_threads = 1
        opts.log_severity_level = 3
        try:
            self.session = ort.InferenceSession(str(self.path), sess_options=opts,
                                                providers=["CPUExecutionProvider"])
        except Exception as e:  # onnxruntime raises its own (Fail, InvalidProtobuf, ...)
            raise PolicyError(f"{self.path}: not a loadable ONNX model ({e})") from None
        meta = dict(self.session.get_modelmeta().custom_metadata_map)
        try:
            self.contract = PolicyContract.from_metadata(meta)
            if perception is not None:
                self.contract.check_against(n_beams=perception.n_beams,
                                            range_min_m=perception.range_min_m,
                                            range_max_m=perception.range_max_m,
                                            scan_rate_hz=scan_rate_hz,
                                            max_speed_m_s=max_speed_m_s,
                                            max_acc_m_s2=max_acc_m_s2,
                                            close_gaps_m=perception.close_gaps_m,
                                            close_gaps_window_deg=perception.close_gaps_window_deg)
            else:
                self.contract.check_against()
        except ContractError as e:
            raise PolicyError(f"{self.path}: {e}") from None
        inputs = {i.name: i for i in self.session.get_inputs()}
        outputs = {o.name: o for o in self.session.get_outputs()}
        c = self.contract
        if c.obs_input not in inputs:
            raise PolicyError(f"{self.path}: obs_input: contract names input {c.obs_input!r}, "
                              f"the model has {sorted(inputs)}")
        if c.action_output not in outputs:
            raise PolicyError(f"{self.path}: action_output: contract names output "
                              f"{c.action_output!r}, the model has {sorted(outputs)}")
        shape = inputs[c.obs_input].shape
        if not shape or not isinstance(shape[-1], int) or shape[-1] != c.obs_size:
            raise PolicyError(f"{self.path}: obs_input: input {c.obs_input!r} has shape {shape}, "
                              f"the contract says {c.n_beams} beams + "
                              f"{c.obs_size - c.n_beams} extra inputs ({c.obs_extra})")
        out_shape = outputs[c.action_output].shape
        if not out_shape or not isinstance(out_shape[-1], int) or out_shape[-1] != 2:
            raise PolicyError(f"{self.path}: action_output: output {c.action_output!r} has shape "
                              f"{out_shape}, the contract's {c.action_meaning!r} is 2 values")
        self._in, self._out = c.obs_input, c.action_output
        self._batched = len(shape) == 2
        self.inference_ms: deque[float] = deque(maxlen=timing_window)
        self.failures = 0
        #: the last inference's output before the contract's clip and scale (2 floats, maybe
        #: non-finite); None where the last ``act`` ran no inference
        self.last_raw: list[float] | None = None

    @property
    def action_scale_m_s(self) -> float:
        return self.contract.action_scale_m_s

    @property
    def needs_velocity(self) -> bool:
        return self.contract.obs_extra == "body_velocity_xy"

    def act(self, obs: np.ndarray,
            body_velocity: tuple[float, float] | None = None) -> tuple[float, float]:
        """One decision: observation ``(n_beams,)`` → ``(forward, left)`` m/s in body FLU.

        A policy whose contract asks for ``body_velocity_xy`` also gets the measured body
        velocity (forward, left) in m/s; without a finite one it fails (the supervisor
        hovers) rather than guess. The raw action is clipped to the contract's
        [low, high] and multiplied by its ``action_scale_m_s``. Raises
        :class:`PolicyFailure` on any inference error or a non-finite output (counted in
        :attr:`failures`).
        """
        self.last_raw = None
        obs = np.asarray(obs, dtype=np.float32).reshape(-1)
        if self.needs_velocity:
            if body_velocity is None or not np.all(np.isfinite(body_velocity)):
                self.failures += 1
                raise PolicyFailure("policy needs the measured body velocity; the vehicle "
                                    f"reports {body_velocity!r}")
            v = np.clip(np.asarray(body_velocity, dtype=np.float32)
                        / np.float32(self.contract.action_scale_m_s), -1.0, 1.0)
            obs = np.concatenate([obs, v.astype(np.float32)])
        x = obs.reshape(1, -1) if self._batched else obs
        t0 = time.perf_counter()
        try:
            out = self.session.run([self._out], {self._in: x})[0]
        except Exception as e:
            self.failures += 1
            raise PolicyFailure(f"inference failed: {e}") from None
        finally:
            self.inference_ms.append((time.perf_counter() - t0) * 1e3)
        a = np.asarray(out, dtype=np.float64).reshape(-1)
        self.last_raw = a[:2].tolist()
        if a.size < 2 or not np.all(np.isfinite(a[:2])):
            self.failures += 1
            raise PolicyFailure(f"policy output not finite or too short: {a[:4].tolist()}")
        c = self.contract
        a = np.clip(a[:2], c.action_low, c.action_high) * c.action_scale_m_s
        return float(a[0]), float(a[1])

    def timing(self) -> dict[str, float]:
        """Inference time statistics over the recent window (ms)."""
        if not self.inference_ms:
            return {"inference_ms_p50": 0.0, "inference_ms_p99": 0.0, "inference_ms_max": 0.0}
        arr = np.asarray(self.inference_ms)
        return {"inference_ms_p50": float(np.percentile(arr, 50)),
                "inference_ms_p99": float(np.percentile(arr, 99)),
                "inference_ms_max": float(arr.max())}
