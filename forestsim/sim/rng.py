"""Counter-based random numbers of the simulator's compiled loops (:mod:`forestsim.sim.kernel`).

Draw ``q`` of the stream ``key`` is SplitMix64's output function of ``key + (q + 1)·φ``: a
pure function of ``(key, q)``, so a world's noise does not depend on which other worlds are in
the batch or on the order in which a compiled loop visits them. Uniforms and normals are made
from single draws (a normal by the quantile function: one uniform per sample).
"""

from __future__ import annotations

import math

import numpy as np

try:
    import numba
except ImportError as exc:  # pragma: no cover - numba is in the sim extra
    raise ImportError("forestsim needs numba (pip install -e '.[sim]')") from exc


def _jit(fn):
    return numba.njit(cache=True, nogil=True)(fn)


_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_MIX1 = np.uint64(0xBF58476D1CE4E5B9)
_MIX2 = np.uint64(0x94D049BB133111EB)
_S30, _S27, _S31, _S11 = np.uint64(30), np.uint64(27), np.uint64(31), np.uint64(11)
_S0, _S12, _S24, _S40 = np.uint64(0), np.uint64(12), np.uint64(24), np.uint64(40)


@_jit
def draw(key: np.uint64, counter: int) -> np.uint64:
    """Draw ``counter`` of the stream ``key``: SplitMix64's output function (64 bits)."""
    z = key + np.uint64(counter + 1) * _GOLDEN
    z = (z ^ (z >> _S30)) * _MIX1
    z = (z ^ (z >> _S27)) * _MIX2
    return z ^ (z >> _S31)


@_jit
def uniform(key: np.uint64, counter: int) -> float:
    """A uniform in [0, 1) with 53 random bits."""
    return float(np.int64(draw(key, counter) >> _S11)) * (1.0 / 9007199254740992.0)


@_jit
def _field(z: np.uint64, shift: np.uint64, bits: int) -> float:
    """Bits ``shift .. shift+bits`` of ``z`` as a uniform in (0, 1), at the centre of its
    2^-bits cell (via int64: the signed conversion to float is one instruction)."""
    k = np.int64((z >> shift) & np.uint64((1 << bits) - 1))
    return (float(k) + 0.5) * (1.0 / (1 << bits))


@_jit
def _sample_uniforms(z: np.uint64) -> tuple[float, float, float, float]:
    """A sample's four uniforms from its one draw: the true and the reported angle's jitter
    (12 bits each: steps of 1/4096 of the jitter, µm at 16 m), the dropout (16 bits) and
    the range noise (24 bits: the normal quantile reaches ±5.3 σ)."""
    return (_field(z, _S0, 12), _field(z, _S12, 12), _field(z, _S24, 16),
            _field(z, _S40, 24))


# Acklam's rational approximation of the standard normal quantile (relative error
# < 1.15e-9): a uniform → a normal draw with one division in the central 95 %, and a log
# and a square root only in the tails — several times cheaper than Box–Muller's log, sqrt,
# cos and sin, and one uniform per sample.
_A = (-3.969683028665376e+01, 2.209460984245205e+02, -2.759285104469687e+02,
      1.383577518672690e+02, -3.066479806614716e+01, 2.506628277459239e+00)
_B = (-5.447609879822406e+01, 1.615858368580409e+02, -1.556989798598866e+02,
      6.680131188771972e+01, -1.328068155288572e+01)
_C = (-7.784894002430293e-03, -3.223964580411365e-01, -2.400758277161838e+00,
      -2.549732539343734e+00, 4.374664141464968e+00, 2.938163982698783e+00)
_D = (7.784695709041462e-03, 3.224671290700398e-01, 2.445134137142996e+00,
      3.754408661907416e+00)
_P_LOW = 0.02425


@_jit
def _quantile_central(u: float) -> float:
    """Φ⁻¹(u) by the central formula (exact to 1.15e-9 for _P_LOW ≤ u ≤ 1 − _P_LOW)."""
    q = u - 0.5
    r = q * q
    return (((((_A[0] * r + _A[1]) * r + _A[2]) * r + _A[3]) * r + _A[4]) * r + _A[5]) * q / \
        (((((_B[0] * r + _B[1]) * r + _B[2]) * r + _B[3]) * r + _B[4]) * r + 1.0)


@_jit
def normal_quantile(u: float) -> float:
    """Φ⁻¹(u) for u in (0, 1)."""
    if u < _P_LOW or u > 1.0 - _P_LOW:
        q = math.sqrt(-2.0 * math.log(min(u, 1.0 - u)))
        x = (((((_C[0] * q + _C[1]) * q + _C[2]) * q + _C[3]) * q + _C[4]) * q + _C[5]) / \
            ((((_D[0] * q + _D[1]) * q + _D[2]) * q + _D[3]) * q + 1.0)
        return x if u < 0.5 else -x
    return _quantile_central(u)


@_jit
def normal(key: np.uint64, counter: int) -> float:
    """A standard normal draw: Φ⁻¹ of a 53-bit uniform in (0, 1)."""
    return normal_quantile(_field(draw(key, counter), _S11, 53))
