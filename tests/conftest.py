"""Fixtures shared by the test files (the plain functions they share are in testlib.py)."""

from __future__ import annotations

from pathlib import Path

import pytest


@pytest.fixture
def make_flight(tmp_path: Path):
    """Start SITL flights (``forestsim.sitl.demo.Flight``) in the test's temp dir; each is
    stopped at the end of the test."""
    from forestsim.sitl.demo import Flight

    flights: list[Flight] = []

    def make(opts, plan=None, **kw) -> Flight:
        f = Flight(opts, plan, workdir=tmp_path / f"flight{len(flights)}", **kw)
        f.workdir.mkdir(parents=True, exist_ok=True)
        flights.append(f)
        return f.start()

    try:
        yield make
    finally:
        for f in flights:
            f.stop()
