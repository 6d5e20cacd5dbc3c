"""The supervisor's VERIFY evidence: ``verify_from_samples`` judging perception's pose samples
with the task's success detector, and ``PoseSampler`` collecting them while the policy runs.

Poses are the objects' real catalog geometry at the seeded scene's rest pose; the sampler reads
them from a replayed perception (what ``perception/pose`` answers in tracking mode: a stamped
pose, or an error while the hand hides the object)."""

from __future__ import annotations

import math
import threading

import numpy as np
import pytest

from services.supervisor.core import parse_request
from services.supervisor.node import PoseSampler, SimWasReset, verify_from_samples
from shared.errors import OfaError
from shared.objects.scenes import EVAL_SEED, make_scene


def rest_pose(task: str) -> dict:
    obj = next(o for o in make_scene(task, "in", EVAL_SEED).to_json()["objects"] if o["role"] == "target")
    return {"position": obj["position"], "quaternion_xyzw": obj["quaternion_xyzw"]}


def request(task: str):
    return parse_request({"task": task})


def about_x(deg: float) -> list:
    half = math.radians(deg) / 2
    return [math.sin(half), 0.0, 0.0, math.cos(half)]


def lift(rest: dict, t0: float, t1: float, height: float, quat=None, dt: float = 0.1) -> list:
    """Samples every ``dt`` from ``t0`` to ``t1`` with the object ``height`` above its rest pose."""
    x, y, z = rest["position"]
    quat = rest["quaternion_xyzw"] if quat is None else quat
    return [(float(t), [x, y, z + height], list(quat)) for t in np.arange(t0, t1 + 1e-9, dt)]


# ------------------------------------------------------------------ verify_from_samples


def test_a_cup_lifted_and_held_long_enough_is_a_success():
    rest = rest_pose("grasp_cup")
    samples = lift(rest, 0.0, 1.0, 0.0) + lift(rest, 1.1, 3.5, 0.08)   # 2.4 s at 8 cm
    verdict = verify_from_samples(request("grasp_cup"), rest, samples)
    assert verdict["success"] is True
    assert verdict["peak_height"] == pytest.approx(0.08, abs=1e-6) and verdict["longest_hold"] >= 2.0
    assert "lifted at most 8.0 cm (need 5)" in verdict["detail"] and f"{len(samples)} observations" in verdict["detail"]


@pytest.mark.parametrize("height, until, why", [
    (0.0, 4.0, "never lifted"),
    (0.03, 4.0, "lifted less than the 5 cm the task needs"),
    (0.08, 2.5, "lifted, but held 1.4 s of the 2 s"),
])
def test_a_cup_not_lifted_or_not_held_is_not_a_success(height, until, why):
    rest = rest_pose("grasp_cup")
    samples = lift(rest, 0.0, 1.0, 0.0) + lift(rest, 1.1, until, height)
    verdict = verify_from_samples(request("grasp_cup"), rest, samples)
    assert verdict["success"] is False, why
    assert verdict["peak_height"] == pytest.approx(height, abs=1e-6)


def test_a_drop_breaks_the_hold_and_the_hold_must_be_unbroken():
    rest = rest_pose("grasp_cup")
    samples = (lift(rest, 0.0, 1.5, 0.08) + lift(rest, 1.6, 1.8, 0.0)    # 1.5 s up, dropped,
               + lift(rest, 1.9, 3.3, 0.08))                              # 1.4 s up again
    verdict = verify_from_samples(request("grasp_cup"), rest, samples)
    assert verdict["success"] is False and verdict["longest_hold"] == pytest.approx(1.5, abs=1e-6)


def test_a_success_is_kept_when_the_object_is_set_down_after_the_hold():
    rest = rest_pose("grasp_cup")
    samples = lift(rest, 0.0, 2.5, 0.08) + lift(rest, 2.6, 3.5, 0.0)
    assert verify_from_samples(request("grasp_cup"), rest, samples)["success"] is True


def test_samples_are_judged_in_time_order_whatever_order_they_arrive_in():
    rest = rest_pose("grasp_cup")
    samples = lift(rest, 0.0, 1.0, 0.0) + lift(rest, 1.1, 3.5, 0.08)
    in_order = verify_from_samples(request("grasp_cup"), rest, samples)
    shuffled = [samples[i] for i in np.random.default_rng(0).permutation(len(samples))]
    assert verify_from_samples(request("grasp_cup"), rest, shuffled) == in_order
    assert verify_from_samples(request("grasp_cup"), rest, samples[::-1]) == in_order
    assert in_order["success"] is True and in_order["longest_hold"] == pytest.approx(2.4)


def test_a_cup_that_tipped_over_is_not_lifted_though_its_frame_rose():
    """Upside down on the table the cup's frame (at its base) is 10 cm up: height is measured
    at the object's lowest point, so it has not been lifted at all."""
    rest = rest_pose("grasp_cup")
    upside_down = about_x(180.0)
    samples = lift(rest, 0.0, 1.0, 0.0) + lift(rest, 1.1, 4.0, 0.10, quat=upside_down)
    verdict = verify_from_samples(request("grasp_cup"), rest, samples)
    assert verdict["success"] is False and verdict["peak_height"] == pytest.approx(0.0, abs=1e-6)
    assert verdict["tilt_deg"] == pytest.approx(180.0, abs=1e-3)
    # the same cup really lifted while tipped 90 degrees in the hand counts: only the tray must stay level
    side = about_x(90.0)   # lying on its side its lowest point is 4 cm below its axis
    samples = lift(rest, 0.0, 1.0, 0.0) + lift(rest, 1.1, 3.5, 0.04 + 0.08, quat=side)
    assert verify_from_samples(request("grasp_cup"), rest, samples)["success"] is True


@pytest.mark.parametrize("tilt, success", [(5.0, True), (20.0, False)])
def test_the_tray_must_stay_level_while_held(tilt, success):
    rest = rest_pose("lift_tray")
    # tilted about x, the tray's 0.4 m length (y) dips 0.2 sin(tilt) at its low end: that end 8 cm up
    height = 0.08 + 0.2 * math.sin(math.radians(tilt))
    samples = lift(rest, 0.0, 1.0, 0.0) + lift(rest, 1.1, 3.5, height, quat=about_x(tilt))
    verdict = verify_from_samples(request("lift_tray"), rest, samples)
    assert verdict["success"] is success and verdict["tilt_deg"] == pytest.approx(tilt, abs=1e-3)


def test_too_few_samples_cannot_show_a_hold():
    rest = rest_pose("grasp_cup")
    verdict = verify_from_samples(request("grasp_cup"), rest, [])
    assert verdict == {"success": False, "detail": "no pose of the object was observed during manipulation"}
    one = lift(rest, 3.0, 3.0, 0.08)                    # one look, high up: no hold seen
    verdict = verify_from_samples(request("grasp_cup"), rest, one)
    assert verdict["success"] is False and verdict["longest_hold"] == 0.0 and "1 observations" in verdict["detail"]


# ------------------------------------------------------------------ PoseSampler


class ReplayedPerception:
    """``ports.pose`` as perception answers it in tracking mode, one reply per call: a pose dict
    or an OfaError; once the replies run out it reports ``done`` and answers no_frame."""

    def __init__(self, replies: list):
        self.replies = list(replies)
        self.done = threading.Event()
        self.tracked = []

    def pose(self, obj: str, track: bool = False) -> dict:
        self.tracked.append(track)
        if not self.replies:
            self.done.set()
            raise OfaError("no camera frame", code="no_frame")
        reply = self.replies.pop(0)
        if isinstance(reply, Exception):
            raise reply
        return reply


def replies(samples: list) -> list[dict]:
    return [{"object": "cup", "stamp": t, "position": p, "quaternion_xyzw": q, "score": 0.9} for t, p, q in samples]


def sample(replayed: ReplayedPerception) -> PoseSampler:
    with PoseSampler(replayed, "cup", period_s=0.002) as sampler:
        assert replayed.done.wait(20), "the sampler stopped asking perception"
    assert not sampler.thread.is_alive()
    return sampler


def test_the_sampler_tracks_the_object_keeps_each_frame_once_and_counts_misses():
    rest = rest_pose("grasp_cup")
    poses = replies(lift(rest, 0.0, 3.0, 0.08))
    hidden = OfaError("cup is not in view", code="not_found")
    # perception answers from its newest frame: asked faster than frames come, it repeats one
    sequence = [poses[0], poses[0], hidden, poses[1], hidden, poses[1]] + poses[2:]
    replayed = ReplayedPerception(sequence)
    sampler = sample(replayed)
    assert [s[0] for s in sampler.samples] == [p["stamp"] for p in poses]
    assert sampler.failures["not_found"] == 2          # the two hidden frames
    assert all(replayed.tracked)
    assert verify_from_samples(request("grasp_cup"), rest, sampler.samples)["success"] is True


def test_a_sim_reset_mid_task_does_not_stop_the_sampler():
    rest = rest_pose("grasp_cup")
    before = replies(lift(rest, 10.0, 13.0, 0.08))    # the sim's clock at 10-13 s, then a reset
    after = replies(lift(rest, 0.0, 1.0, 0.0))        # back to 0: the clock went backwards
    sampler = sample(ReplayedPerception(before + after))
    stamps = [s[0] for s in sampler.samples]
    assert stamps[-len(after):] == [p["stamp"] for p in after]   # it kept sampling after the reset


def test_a_sim_reset_mid_task_leaves_only_the_samples_after_it_and_verify_refuses_to_judge():
    """Before the reset the object was up (the previous scene's evidence); after it, the new
    scene's object stands still, its frames stamped from 0 again. The sampler keeps only the new
    scene's poses, and verify says the task cannot be judged rather than calling it a success."""
    rest = rest_pose("grasp_cup")
    before = replies(lift(rest, 0.0, 3.0, 0.08))      # 3 s up: a success on its own
    after = replies(lift(rest, 0.0, 1.5, 0.0))        # the same stamps again, at rest
    sampler = sample(ReplayedPerception(before + after))
    assert [s[0] for s in sampler.samples] == [p["stamp"] for p in after]
    assert sampler.rewinds == [(pytest.approx(3.0), 0.0)]
    with pytest.raises(SimWasReset, match="the sim was reset during the manipulation") as err:
        verify_from_samples(request("grasp_cup"), rest, sampler.samples, sampler.rewinds)
    assert err.value.code == "sim_reset"
    assert verify_from_samples(request("grasp_cup"), rest, sampler.samples)["success"] is False
