"""The closed loop of the live policy (pure core: no Zenoh).

At the policy's rate (the dataset's fps): observe (camera frame + robot state of one instant),
build the observation with ``shared.observation`` — the same function training used — predict
an action chunk when the selector needs one (chunk execution or temporal ensembling), turn the
next relative action back into absolute palm + finger targets with the pre-manipulation pose,
and send it to the robot as one servo step. The transport (how to observe, how to send, how to
wait) is injected, so the loop is the same in realtime and in lockstep, and testable alone.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from services.policy.inference import NonFinitePrediction, Policy, make_action_selector
from shared.errors import OfaError
from shared.observation import action_from_vector, build_observation
from shared.observer import STAMP_RESOLUTION_S
from shared.robot import description as d


class SimReset(OfaError):
    """The robot's clock went back during a run: the sim was reset under it, and what the run
    observed before no longer describes the scene."""

    code = "sim_reset"


class RunClock:
    """The robot time a run has seen. Robot time only moves forward while a run goes on; a state
    stamped earlier than one already seen means the sim was reset (its clock starts again at 0),
    and every wait for a later robot time would wait for ever."""

    def __init__(self, stamp: float | None = None):
        self.latest = stamp

    def rewound(self, stamp: float) -> bool:
        return self.latest is not None and stamp < self.latest - STAMP_RESOLUTION_S

    def check(self, state):
        """``state`` if its stamp is not before the latest seen, else :class:`SimReset`."""
        if self.rewound(state.stamp):
            raise SimReset(f"the sim was reset during the run (the robot's clock went back from "
                           f"{self.latest:.3f} s to {state.stamp:.3f} s)", from_s=round(self.latest, 6),
                           to_s=round(float(state.stamp), 6))
        self.latest = float(state.stamp)
        return state


@dataclass
class RunSettings:
    selector: str = "chunk"             # chunk | ensemble
    n_action_steps: int | None = None   # chunk execution: steps executed per chunk (default: all)
    ensemble_m: float = 0.01
    max_duration_s: float = 8.0


@dataclass
class RunResult:
    steps: int = 0
    chunks: int = 0
    stopped: str = ""
    inference_ms: list = field(default_factory=list)
    observation_ms: list = field(default_factory=list)
    error: str | None = None

    def to_json(self) -> dict:
        med = lambda xs: round(float(np.median(xs)), 2) if xs else None
        return {"ok": self.error is None, "steps": self.steps, "chunks": self.chunks, "stopped": self.stopped,
                "inference_ms_median": med(self.inference_ms), "observation_ms_median": med(self.observation_ms),
                "error": self.error}


def current_action(state) -> np.ndarray:
    """(2, 13) palm pose + finger positions of the robot now (what an unused hand keeps)."""
    hands = np.stack([np.asarray(state.position)[d.hand_slice(s)] for s in d.SIDES])
    return np.concatenate([np.asarray(state.palm_poses), hands], axis=1)


HAND_SHAPING_SPEED = 0.5   # of the fingers' velocity limits (the demonstrator's hand takes its shape in a ~0.7 s descent)


def hand_shaping(state, sides, hand_shape: np.ndarray, fps: float) -> tuple[np.ndarray, np.ndarray]:
    """Servo steps at ``fps`` that take the hands of ``sides`` from where they are to their
    pre-manipulation shape ``hand_shape`` (6,), the palms held where they are: (K, 2, 7) palm
    poses and (K, 2, 6) finger targets, K >= 1, every finger moving linearly at no more than
    HAND_SHAPING_SPEED of its velocity limit."""
    now = current_action(state)
    goal = now.copy()
    for side in sides:
        goal[d.SIDES.index(side), 7:] = hand_shape
    speed = np.stack([d.VELOCITY_LIMIT[d.hand_slice(s)] for s in d.SIDES]) * HAND_SHAPING_SPEED
    k = max(1, int(np.ceil(float(np.max(np.abs(goal[:, 7:] - now[:, 7:]) / speed)) * fps)))
    fingers = now[None, :, 7:] + (np.arange(1, k + 1) / k)[:, None, None] * (goal - now)[None, :, 7:]
    return np.repeat(now[None, :, :7], k, axis=0), fingers


def run_closed_loop(policy: Policy, pre_manipulation: np.ndarray, observe: Callable, send: Callable,
                    kinematics, settings: RunSettings, stop: threading.Event,
                    on_chunk: Callable | None = None, on_crop: Callable | None = None,
                    ablate: Callable | None = None) -> RunResult:
    """``observe() -> (frame, state)``; ``send(action (2,13), step) -> None`` (returns once the
    step is executed, or after one period in realtime); ``on_chunk(absolute (k,2,13))``;
    ``ablate(observation) -> observation``: what the model receives instead (an image ablation).

    An ``observe`` or ``send`` that raises :class:`SimReset` (the sim was reset under the run) or
    a ``TimeoutError`` (the robot or the camera went quiet) ends the run with that error."""
    cfg = policy.observation_config
    selector = make_action_selector(settings.selector, policy.chunk_size,
                                    n_action_steps=settings.n_action_steps, ensemble_m=settings.ensemble_m)
    result = RunResult()
    horizon = int(round(settings.max_duration_s * policy.fps))
    for step in range(horizon):
        if stop.is_set():
            result.stopped = "aborted"
            return result
        try:
            frame, state = observe()
        except (SimReset, TimeoutError) as exc:
            return _interrupted(result, exc)
        now = current_action(state)
        if selector.needs_chunk():
            t0 = time.perf_counter()
            obs = build_observation(cfg, frame.rgb, frame.K, frame.T_world_camera, state.position,
                                    state.palm_poses, pre_manipulation, kinematics)
            if ablate is not None:
                obs = ablate(obs)
            t1 = time.perf_counter()
            try:
                chunk = policy.predict(obs)
            except NonFinitePrediction as exc:
                result.stopped, result.error = "nan", str(exc)
                return result
            result.observation_ms.append((t1 - t0) * 1e3)
            result.inference_ms.append((time.perf_counter() - t1) * 1e3)
            result.chunks += 1
            selector.add_chunk(chunk)
            if on_chunk:
                on_chunk(action_from_vector(cfg, chunk, pre_manipulation, now))
            if on_crop:
                on_crop(obs)
        action = action_from_vector(cfg, selector.next_action(), pre_manipulation, now)
        if not np.all(np.isfinite(action)):
            result.stopped, result.error = "nan", "the selected action is not finite"
            return result
        try:
            send(action, step)
        except (SimReset, TimeoutError) as exc:
            return _interrupted(result, exc)
        result.steps += 1
    result.stopped = "horizon"
    return result


def _interrupted(result: RunResult, exc: Exception) -> RunResult:
    if isinstance(exc, SimReset):
        result.stopped, result.error = "sim_reset", exc.message
    else:
        result.stopped, result.error = "timeout", str(exc)
    return result
