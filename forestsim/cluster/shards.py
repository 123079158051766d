"""``forestsim evaluate … --ray``: the forests of an evaluation split into shards, each a
Ray task.

Forest ``k``'s seed and noise stream depend only on ``(seed, k)`` (see
:mod:`forestsim.evaluate`), so a shard flies its range of forests exactly as the serial
evaluation does, and :func:`forestsim.evaluate.summarise` of all shards' flights is the
serial result — exactly for an ONNX policy; an SB3 ``.zip`` runs through torch, whose matrix
products round differently with the batch size, so its figures can differ in the last digits
(as the serial evaluation's do with another ``--batch``). The policy file travels through
Ray's object store, so workers need no shared disk. A worker process that dies loses only
its shard, which Ray runs again (``max_retries``); an exception in the shard's own code is
not retried (it would fail again).
"""

from __future__ import annotations

import hashlib
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from forestsim.cluster import connect
from forestsim.evaluate import EvaluationInterrupted, fly_episodes, summarise
from forestsim.runs import ActFn, load_policy
from forestsim.sim.config import WorldConfig

SHARD_EPISODES = 50  # forests per Ray task (benchmarks/bench_scale.py: overhead < 5 %)
MAX_RETRIES = 3  # runs of a shard after its worker died

# the action function of each policy this worker process has loaded, by content hash
_POLICIES: dict[str, ActFn] = {}


def shard_ranges(episodes: int, shard: int) -> list[tuple[int, int]]:
    """``[first, stop)`` of each shard, in order, covering ``0 … episodes - 1``."""
    if shard < 1:
        raise ValueError(f"--shard-size must be at least 1, not {shard}")
    return [(a, min(a + shard, episodes)) for a in range(0, episodes, shard)]


def policy_blob(path: str | Path) -> tuple[str, bytes]:
    """A policy file as it travels to the workers: its suffix and its bytes."""
    p = Path(path)
    return p.suffix, p.read_bytes()


def _policy(blob: tuple[str, bytes]) -> ActFn:
    suffix, data = blob
    key = hashlib.sha256(data).hexdigest()
    if key not in _POLICIES:
        with tempfile.TemporaryDirectory() as d:
            f = Path(d) / f"policy{suffix}"
            f.write_bytes(data)
            _POLICIES[key] = load_policy(f)
    return _POLICIES[key]


def fly_shard(blob: tuple[str, bytes], world: WorldConfig, seed: int, first: int, stop: int,
              batch: int) -> list[dict]:
    """One shard's per-flight records (what a Ray task runs)."""
    return fly_episodes(_policy(blob), world, seed, first, stop, batch)


def evaluate_sharded(policy: str | Path, world: WorldConfig, episodes: int = 100,
                     seed: int = 0, batch: int = 50, shard: int | None = None,
                     address: str | None = None, num_cpus: int | None = None,
                     progress: bool = True, max_retries: int = MAX_RETRIES,
                     task: Callable[..., list[dict]] = fly_shard,
                     timings: list[dict] | None = None) -> dict:
    """:func:`forestsim.evaluate.evaluate` of ``policy`` on Ray; the same dict.

    ``task`` is the function a shard runs (:func:`fly_shard`, or a wrapper of it);
    ``timings``, when given, receives each shard's ``first``, ``stop`` and its wall time in
    the worker (``run_s``) and from submission to result (``total_s``)."""
    ranges = shard_ranges(episodes, SHARD_EPISODES if shard is None else shard)
    ray = connect(address, num_cpus)
    remote = ray.remote(num_cpus=1, max_retries=max_retries, retry_exceptions=False)(_timed)
    blob = ray.put(policy_blob(policy))
    t_submit = time.perf_counter()
    pending = {remote.remote(task, blob, world, seed, a, b, min(batch, b - a)): (a, b)
               for a, b in ranges}
    results: list[dict] = []
    bar = _bar(episodes, progress)
    try:
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1)
            a, b = pending.pop(done[0])
            flights, run_s = ray.get(done[0])
            results.extend(flights)
            if timings is not None:
                timings.append({"first": a, "stop": b, "run_s": run_s,
                                "total_s": time.perf_counter() - t_submit})
            bar.update(b - a)
    except KeyboardInterrupt:
        for ref in pending:
            ray.cancel(ref, force=True)
        raise EvaluationInterrupted(summarise(results)) from None
    finally:
        bar.close()
    return summarise(results)


def _timed(task: Callable[..., list[dict]], *args: Any) -> tuple[list[dict], float]:
    t0 = time.perf_counter()
    out = task(*args)
    return out, time.perf_counter() - t0


def _bar(total: int, enabled: bool) -> Any:
    from tqdm import tqdm

    return tqdm(total=total, unit="forest", desc="shards", file=sys.stderr,
                disable=not enabled, dynamic_ncols=True)
