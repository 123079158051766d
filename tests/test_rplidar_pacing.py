"""The revolution pacer decides when the transports wake up (rplidar_driver.pacing)."""

import numpy as np

from rplidar_driver import protocol as P
from rplidar_driver.pacing import RevolutionPacer
from rplidar_driver.scan import Scan

ULTRA = P.ScanMode(id=3, name="Sensitivity", us_per_sample=62.5, max_distance_m=16.0,
                   answer_type=P.ANS_ULTRA_CAPSULED)


def scan_ending(t: float) -> Scan:
    z = np.zeros(1)
    return Scan(angle_deg=z, distance_m=z, quality=z.astype(int), t_sample=z + t,
                timestamp=t, mode="Sensitivity")


def test_polls_until_the_period_is_known():
    p = RevolutionPacer(poll_s=0.01)
    assert p.next_wait(ULTRA, now=100.0) == 0.01
    p.delivered([scan_ending(100.0)])
    assert p.next_wait(ULTRA, now=100.001) == 0.01  # one revolution: no period yet


def test_sleeps_until_the_next_revolution_plus_its_closing_packet():
    p = RevolutionPacer(poll_s=0.01)
    p.delivered([scan_ending(100.0), scan_ending(100.1)])
    assert abs(p.period_s - 0.1) < 1e-9
    packet = 96 * 62.5e-6  # an ultra capsule: 96 samples at 16 k/s
    want = 0.1 + 1.5 * packet + 0.002 - 0.005
    assert abs(p.next_wait(ULTRA, now=100.105) - want) < 1e-9
    # that wake-up found nothing: poll from then on, until a revolution arrives
    assert p.next_wait(ULTRA, now=100.21) == 0.01
    p.delivered([scan_ending(100.2)])
    assert p.next_wait(ULTRA, now=100.2) > 0.09


def test_never_sleeps_past_two_periods_and_ignores_restarts():
    p = RevolutionPacer(poll_s=0.01)
    p.delivered([scan_ending(10.0), scan_ending(10.1)])
    p.delivered([scan_ending(30.0)])  # a 20 s gap (scan restarted): not a period
    assert abs(p.period_s - 0.1) < 1e-9
    assert abs(p.next_wait(ULTRA, now=0.0) - 0.2) < 1e-9  # clock stepped back: capped
    p.delivered([scan_ending(30.1)])
    assert p.next_wait(ULTRA, now=31.0) == 0.01  # long overdue: poll
