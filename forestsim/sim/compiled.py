"""Whether the simulator's compiled code is in numba's on-disk cache, so a cold start (the
first run after installing or changing the simulator) can say why it is silent."""

from __future__ import annotations

import sys
from typing import TextIO

COMPILE_NOTICE = "forestsim: compiling the simulator (first run only, ~20 s)…"


def cache_is_cold() -> bool:
    """True when the simulator's step or scan has no cached machine code for its current
    source; False when it has, or when numba's cache cannot be inspected."""
    try:
        from numba.core.caching import FunctionCache

        from forestsim.sim import kernel

        for fn in (kernel.advance, kernel.scan_worlds):
            cache = fn._cache
            if isinstance(cache, FunctionCache) and not cache._cache_file._load_index():
                return True
    except Exception:  # numba internals moved: say nothing rather than fail a run
        return False
    return False


def announce_compile(stream: TextIO | None = None) -> bool:
    """Print :data:`COMPILE_NOTICE` when the cache is cold; True when it was printed."""
    if not cache_is_cold():
        return False
    print(COMPILE_NOTICE, file=stream or sys.stderr, flush=True)
    return True
