"""The robot's URDF in Rerun, posed from joint positions: the robot service's live view, the
dataset replay and the evaluation recordings all draw it the same way."""

from __future__ import annotations

import numpy as np

from shared.robot.kinematics import RobotKinematics
from shared.robot.urdf import URDF_PATH


class RobotModel:
    def __init__(self):
        from rerun.urdf import UrdfTree

        self.tree = UrdfTree.from_file_path(URDF_PATH)
        self.joints = [j for j in self.tree.joints() if j.joint_type in ("revolute", "continuous")]

    def log_static(self, recording=None) -> None:
        """Geometry and fixed transforms, once per recording (None: the active one)."""
        self.tree.log_urdf_to_recording(recording=recording)

    def transforms(self, q: np.ndarray) -> list[tuple[str, object]]:
        """``(entity, Transform3D)`` of every moving joint at the canonical joint vector ``q``."""
        positions = RobotKinematics.all_joint_positions(q)
        return [(f"transforms/{j.name}", j.compute_transform(positions[j.name], clamp=False)) for j in self.joints]
