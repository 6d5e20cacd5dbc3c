"""Task success (shared/success.py), the one detector behind the demonstrator, `ofa eval` and
the supervisor's verify: lifted by the task's height, held without a break, level for the tray."""

import math

import numpy as np
import pytest

from shared.success import SuccessDetector

UPRIGHT = [0.0, 0.0, 0.0, 1.0]
REST = 0.75


def tilted(deg):
    half = math.radians(deg) / 2
    return [math.sin(half), 0.0, 0.0, math.cos(half)]


def feed(detector, heights, dt=0.1, quat=UPRIGHT):
    status = None
    for k, h in enumerate(heights):
        status = detector.update(k * dt, [0.5, -0.2, REST + h], quat)
    return status


def test_lifted_and_held_for_the_hold_time_succeeds():
    det = SuccessDetector.for_task("grasp_cup", [0.5, -0.2, REST])
    status = feed(det, [0.0] * 5 + [0.08] * 19)          # 1.8 s up: not yet
    assert not status.success and status.lifted and status.held_for == pytest.approx(1.8)
    status = feed(det, [0.0] * 5 + [0.08] * 21)
    assert status.success


def test_a_break_in_the_hold_starts_it_again():
    det = SuccessDetector.for_task("grasp_cup", [0.5, -0.2, REST])
    status = feed(det, [0.08] * 15 + [0.02] + [0.08] * 15)   # 1.5 s, a dip, 1.4 s
    assert not status.success
    assert status.longest_hold == pytest.approx(1.4) and status.peak_height == pytest.approx(0.08)


def test_too_low_never_succeeds():
    det = SuccessDetector.for_task("grasp_cup", [0.5, -0.2, REST])
    assert not feed(det, [0.049] * 60).success


def test_success_latches_and_the_peak_says_what_happened_after_a_drop():
    det = SuccessDetector.for_task("grasp_cup", [0.5, -0.2, REST])
    status = feed(det, [0.09] * 25 + [0.0] * 10)
    assert status.success and not status.lifted and status.height == pytest.approx(0.0)
    assert status.peak_height == pytest.approx(0.09) and status.longest_hold == pytest.approx(2.4)
    assert status.to_json()["peak_height"] == pytest.approx(0.09)


def test_the_tray_must_stay_level():
    det = SuccessDetector.for_task("lift_tray", [0.5, 0.0, REST])
    status = feed(det, [0.08] * 30, quat=tilted(14.0))
    assert not status.success and not status.lifted and status.tilt_deg == pytest.approx(14.0)
    level = SuccessDetector.for_task("lift_tray", [0.5, 0.0, REST])
    assert feed(level, [0.08] * 30, quat=tilted(5.0)).success
    # a cup may tilt: only the tray has a level criterion
    assert feed(SuccessDetector.for_task("grasp_cup", [0.5, 0.0, REST]), [0.10] * 30, quat=tilted(40.0)).success


@pytest.mark.parametrize("task", ["catch_loopy", "hold_scanner", "grasp_sanitizer"])
def test_an_object_that_tipped_over_is_not_lifted(task):
    """Tipped onto its side its frame origin rises (Loopy's by 5 cm and more), but its lowest
    point stays on the table: that is not a lift."""
    det = SuccessDetector.for_task(task, [0.5, -0.2, REST])
    quat = tilted(90.0)
    origin_z = REST - det.lowest_point([0.0, 0.0, 0.0], quat)   # resting on the table, on its side
    status = feed(det, [origin_z - REST] * 40, quat=quat)
    assert not status.success and not status.lifted and abs(status.height) < 1e-6
    if task == "catch_loopy":
        assert origin_z - REST >= 0.05  # the frame alone would have passed for lifted


def test_tilt_of_an_upright_object_is_zero():
    det = SuccessDetector.for_task("grasp_cup", [0.5, -0.2, REST])
    assert feed(det, [0.0], quat=UPRIGHT).tilt_deg == pytest.approx(0.0)
    assert np.isfinite(feed(det, [0.0], quat=tilted(180.0)).tilt_deg)
