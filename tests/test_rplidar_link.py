"""The transports' shared stepping: an operation's result or error reaches the script."""

from __future__ import annotations

import pytest

from rplidar_driver.errors import LidarDisconnected
from rplidar_driver.link import Steps
from rplidar_driver.session import Read, Sleep


def _run(script, perform):
    steps = Steps(script)
    for op in steps:
        with steps.outcome():
            steps.value = perform(op)
    return steps.result


def test_results_and_errors_are_handed_to_the_script() -> None:
    def script():
        data = yield Read(0.1)
        try:
            yield Read(0.1)
        except LidarDisconnected as e:
            yield Sleep(0.0)
            return data, str(e)
        return None

    reads = iter([b"\xa5", LidarDisconnected("gone")])

    def perform(op):
        if isinstance(op, Read):
            r = next(reads)
            if isinstance(r, Exception):
                raise r
            return r
        return None

    assert _run(script(), perform) == (b"\xa5", "gone")


def test_an_error_the_script_does_not_handle_propagates() -> None:
    def script():
        yield Read(0.1)
        return "unreachable"

    def perform(op):
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        _run(script(), perform)
