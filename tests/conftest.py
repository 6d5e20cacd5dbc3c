"""Shared fixtures: a real Zenoh router (a Python session in router mode) on a unique port."""

from __future__ import annotations

import os
import sys
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
import zenoh

from deploy.launcher import free_port
from shared.bus import Bus, BusConfig, router_config
from shared.messages import RobotState

ROOT = Path(__file__).resolve().parents[1]
os.environ.setdefault("RERUN_ANALYTICS", "off")


@pytest.fixture
def router_port():
    return free_port()


@pytest.fixture
def router(router_port):
    """A router session in this process, listening on a loopback port of its own."""
    session = zenoh.open(router_config([f"tcp/127.0.0.1:{router_port}"]))
    yield f"tcp/127.0.0.1:{router_port}"
    session.close()


@pytest.fixture
def bus_config(router):
    return BusConfig(connect=[router], robot="test0")


@pytest.fixture
def bus(bus_config):
    with Bus(bus_config) as b:
        yield b


@pytest.fixture
def make_bus(bus_config):
    """Open extra buses (each its own session); all are closed after the test."""
    opened = []

    def make(**overrides):
        cfg = BusConfig(**{**bus_config.__dict__, **overrides})
        b = Bus(cfg)
        opened.append(b)
        return b

    yield make
    for b in opened:
        b.close()


def service_env(router: str, robot: str = "test0", **extra) -> dict:
    """Environment for a service subprocess connected to the test router."""
    env = dict(os.environ)
    env.update(
        OFA_ZENOH_CONNECT=router,
        OFA_ROBOT=robot,
        PYTHONPATH=str(ROOT) + os.pathsep + env.get("PYTHONPATH", ""),
        RERUN="off",
        PYTHONUNBUFFERED="1",
    )
    env.update(extra)
    return env


def robot_state_at(q) -> RobotState:
    """A still robot state at joint positions ``q``, as the robot service would publish it."""
    q = np.asarray(q, dtype=np.float64)
    return RobotState(stamp=0.0, tick=0, mode="idle", servo_done=0, position=q, velocity=np.zeros(len(q)),
                      wrist_poses=np.zeros((2, 7)), palm_poses=np.zeros((2, 7)))


@contextmanager
def bullet_robot():
    """The robot's URDF in a headless PyBullet client: yields (pybullet, client, body, joint infos)."""
    p = pytest.importorskip("pybullet")
    from shared.robot.urdf import URDF_PATH

    client = p.connect(p.DIRECT)
    try:
        body = p.loadURDF(str(URDF_PATH), useFixedBase=True, flags=p.URDF_USE_INERTIA_FROM_FILE,
                          physicsClientId=client)
        yield p, client, body, [p.getJointInfo(body, i, physicsClientId=client)
                                for i in range(p.getNumJoints(body, physicsClientId=client))]
    finally:
        p.disconnect(client)


PYTHON = sys.executable
