"""Drivers: how the robot service reaches the hardware (or its twin).

Every driver speaks the canonical 24-joint vector in radians. The sim driver talks to the sim
service over the bus; real drivers (Realman arms over their JSON/TCP protocol, Inspire hands
over Modbus) implement the same interface and plug in here.
"""

from __future__ import annotations

import threading
import time
from typing import Protocol

import numpy as np

from shared.bus import Bus
from shared.errors import OfaError
from shared.messages import JointState, JointTargets


class DriverError(OfaError):
    code = "driver_error"


class Driver(Protocol):
    lockstep: bool
    physics_hz: float

    def wait_ready(self, timeout_s: float) -> JointState: ...

    def latest(self) -> JointState | None:
        """The newest measured state (realtime), or the state after the last step (lockstep)."""

    def sync(self) -> JointState:
        """The state now, asked of the hardware where it can be (after a sim reset, say)."""

    def send(self, q_target: np.ndarray) -> None:
        """Realtime: command targets now (the hardware runs by itself)."""

    def step(self, q_target: np.ndarray, ticks: int) -> JointState:
        """Lockstep: command targets and advance the world ``ticks`` physics ticks."""


class SimDriver:
    """The PyBullet twin behind the sim service."""

    def __init__(self, bus: Bus, step_timeout_s: float = 30.0):
        self.bus = bus
        self.step_timeout_s = step_timeout_s
        self._latest: JointState | None = None
        self._fresh = threading.Event()
        info = self._scene_info()
        self.lockstep = info["mode"] == "lockstep"
        self.physics_hz = float(info["physics_hz"])
        self._command = bus.publisher(bus.keys.sim_joint_command, drop_when_congested=False)
        if not self.lockstep:
            # In lockstep the step replies are the only truth: the states the sim publishes on
            # its way through a step reach a subscriber in no set order, and a late one would
            # roll the robot's time back to an instant inside the step.
            bus.subscribe(bus.keys.sim_joint_state, self._on_state, decode=JointState, keep_last=1)

    def _scene_info(self, timeout_s: float = 30.0) -> dict:
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                return self.bus.query(self.bus.keys.sim_scene, timeout=5.0)
            except OfaError as exc:
                if time.monotonic() > deadline:
                    raise DriverError(f"the sim service does not answer: {exc.message}") from exc
                time.sleep(0.2)

    def _on_state(self, state: JointState, _key: str) -> None:
        # Newest by arrival: ticks restart at 0 after a sim reset, so they cannot order states.
        self._latest = state
        self._fresh.set()

    def wait_ready(self, timeout_s: float = 30.0) -> JointState:
        if self.lockstep:
            self._latest = self.step(None, 0)
            return self._latest
        if not self._fresh.wait(timeout_s):
            raise DriverError(f"no joint state from the sim within {timeout_s:g} s")
        return self._latest

    def latest(self) -> JointState | None:
        return self._latest

    def sync(self) -> JointState:
        """Lockstep: a zero-tick step, whose reply is the sim's state now (also after a reset,
        which rewinds time). Realtime: the newest state the sim published."""
        return self.step(None, 0) if self.lockstep else self._latest

    def send(self, q_target: np.ndarray) -> None:
        self._command.put(JointTargets(time.monotonic(), 0, np.asarray(q_target, dtype=np.float64)))

    def step(self, q_target: np.ndarray | None, ticks: int) -> JointState:
        if q_target is None:
            request = {"steps": int(ticks)}
        else:
            request = JointTargets(0.0, int(ticks), np.asarray(q_target, dtype=np.float64))
        try:
            state = self.bus.query(self.bus.keys.sim_step, request, timeout=self.step_timeout_s)
        except OfaError as exc:
            raise DriverError(f"sim step failed: {exc.message}", code=exc.code) from exc
        if not isinstance(state, JointState):
            raise DriverError(f"sim step replied with {type(state).__name__}, expected joint_state")
        self._latest = state
        return state
