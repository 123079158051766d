"""Fixtures shared by the test files (the plain functions they share are in testlib.py)."""

from __future__ import annotations

from pathlib import Path

import pytest


@pytest.fixture(autouse=True, scope="session")
def _state_home(tmp_path_factory):
    """Daemons started by tests (and their subprocesses) keep flight recordings in a temp
    dir, not in the user's ~/.local/state."""
    import os

    old = os.environ.get("XDG_STATE_HOME")
    os.environ["XDG_STATE_HOME"] = str(tmp_path_factory.mktemp("state"))
    os.environ.pop("STATE_DIRECTORY", None)
    yield
    if old is None:
        os.environ.pop("XDG_STATE_HOME", None)
    else:
        os.environ["XDG_STATE_HOME"] = old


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
