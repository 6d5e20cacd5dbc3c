"""The perception node through a real Zenoh router: frames in, JSON queries answered, errors."""

from __future__ import annotations

import dataclasses
import threading

import numpy as np
import pytest

from ofa.bench.perception import SimRig, pose_errors
from services.perception.node import PerceptionConfig, PerceptionNode
from shared.errors import RemoteError
from shared.geometry import transform_from_pose
from shared.objects.scenes import make_scene
from tests.conftest import robot_state_at
from tests.test_bus import stream_until, wait_for


@pytest.fixture(scope="module")
def captures():
    with SimRig() as rig:
        # the black scanner where the scene draws its target (seed 0 draws the yellow one)
        target = make_scene("hold_scanner", "in", 0).target
        placement = {"scanner": {"xy": list(target.position[:2]), "yaw": target.yaw}}
        yield (rig.capture("hold_scanner", "in", 0, placement=placement),
               rig.capture("hold_scanner", "in", 0, placement=placement, without=("scanner",)))


@pytest.fixture
def node(make_bus):
    service = PerceptionNode(make_bus(), PerceptionConfig(visualise=False))
    service.start()
    yield service
    service.stop()


def test_node_answers_locate_and_pose_through_the_router(node, bus, captures):
    present, absent = captures
    keys = bus.keys
    with pytest.raises(RemoteError) as error:
        bus.query(keys.perception_pose, {"object": "scanner"}, timeout=10)
    assert error.value.code == "no_frame"

    detections = []
    got = threading.Event()
    bus.subscribe(keys.perception_detection, lambda value, _key: (detections.append(value), got.set()))
    assert stream_until(bus, [(keys.robot_state, robot_state_at(present.joints)), (keys.camera("left"), present.frame)],
                         lambda: node.frames > 0 and node.health_details()["robot_state"])

    reply = bus.query(keys.perception_pose, {"object": "barcode scanner"}, timeout=20)
    assert reply["object"] == "scanner" and reply["frame"] == "world"
    T = transform_from_pose(reply["position"], reply["quaternion_xyzw"])
    errors = pose_errors("scanner", T, present.truth["scanner"])
    assert errors["add_sym"] < 0.1 * errors["diameter"] and errors["translation"] < 0.005
    assert 0.0 < reply["score"] <= 1.0 and reply["timing_ms"]["total"] > 0
    assert reply["frame_seq"] == present.frame.seq

    located = bus.query(keys.perception_locate, {"object": "scanner"}, timeout=20)
    u0, v0, u1, v1 = located["box_xyxy"]
    assert 0 <= u0 <= u1 < present.frame.width and 0 <= v0 <= v1 < present.frame.height
    assert sum(located["mask"]["rle"]["counts"]) == present.frame.width * present.frame.height
    assert got.wait(5) and detections[0]["object"] == "scanner"

    tracked = bus.query(keys.perception_pose, {"object": "scanner", "track": True, "instance": True}, timeout=20)
    assert np.allclose(tracked["position"], reply["position"], atol=0.003) and tracked["tracked"]
    # a sim reset rewinds the clock: a frame older than the tracked pose's is another scene,
    # so the pose is estimated afresh instead of refined from a pose of the old one
    rewound = dataclasses.replace(present.frame, stamp=present.frame.stamp - 1.0, seq=present.frame.seq + 1)
    assert stream_until(bus, [(keys.camera("left"), rewound)],
                         lambda: node.health_details()["last_frame_seq"] == rewound.seq)
    fresh = bus.query(keys.perception_pose, {"object": "scanner", "track": True, "instance": True}, timeout=20)
    assert not fresh["tracked"] and np.allclose(fresh["position"], reply["position"], atol=0.003)
    with pytest.raises(RemoteError, match="perception/pose: track must be true or false") as error:
        bus.query(keys.perception_pose, {"object": "scanner", "track": "yes"}, timeout=10)
    assert error.value.details["field"] == "track"

    with pytest.raises(RemoteError) as error:
        bus.query(keys.perception_pose, {"object": "teapot"}, timeout=10)
    assert error.value.code == "unknown_object" and "scanner" in error.value.message
    with pytest.raises(RemoteError) as error:
        bus.query(keys.perception_locate, {}, timeout=10)
    assert error.value.code == "bad_request"

    assert stream_until(bus, [(keys.camera("left"), absent.frame)],
                         lambda: node.health_details()["last_frame_seq"] == absent.frame.seq)
    with pytest.raises(RemoteError) as error:
        bus.query(keys.perception_locate, {"object": "scanner"}, timeout=20)
    assert error.value.code == "not_found"
