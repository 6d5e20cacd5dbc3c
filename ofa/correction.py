"""How the demonstrator corrects towards the true object, as a teleoperator does.

A demonstration starts where a run does: at the T_m the pipeline computed from perception's
estimate of the object, errors and all (a few millimetres of pose error, the head camera's
calibration error). The person teleoperating the hand sees the real object and grasps it where
it really is: the approach from T_m ends at the grasp on the **true** object. So the correction
is in the motion from T_m on — visible in the hand-focus image, absent from the proprioception
relative to T_m — the situation OFA's observation is designed for.

``corrected(pm, T_estimate, T_true, symmetry)`` keeps T_m and moves the grasps by the rigid
error between estimate and truth. A symmetric object's estimate may differ from the truth by a
symmetry rotation (a cup turned by any angle is the same cup): the error is taken against the
symmetric copy of the truth nearest the estimate, so it is the small physical error only.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from shared.objects.catalog import Symmetry
from shared.pre_manipulation import PreManipulation

CONTINUOUS_STEPS = 3600      # a continuous symmetry is searched in 0.1° steps


def nearest_symmetric_pose(T_true: np.ndarray, T_estimate: np.ndarray, symmetry: Symmetry) -> np.ndarray:
    """The copy of ``T_true`` under the object's symmetry rotations nearest ``T_estimate`` in
    rotation (the same object, the same place)."""
    rotations = symmetry.rotations(CONTINUOUS_STEPS)             # (n, 3, 3), mesh frame
    candidates = T_true[:3, :3] @ rotations                      # the truth, turned by each symmetry
    # angle between two rotations: trace(Ra^T Rb) = 1 + 2 cos θ; the largest trace is the nearest
    traces = np.einsum("nij,ij->n", candidates, T_estimate[:3, :3])
    T = T_true.copy()
    T[:3, :3] = candidates[int(np.argmax(traces))]
    return T


def object_error(T_estimate: np.ndarray, T_true: np.ndarray, symmetry: Symmetry) -> np.ndarray:
    """The world-frame rigid motion that takes the estimated object onto the true one (4x4)."""
    return nearest_symmetric_pose(T_true, T_estimate, symmetry) @ np.linalg.inv(T_estimate)


def corrected(pm: PreManipulation, T_estimate: np.ndarray, T_true: np.ndarray, symmetry: Symmetry) -> PreManipulation:
    """``pm`` (planned from the estimate) with its T_m kept and its grasps moved onto the true
    object."""
    error = object_error(T_estimate, T_true, symmetry)
    return dataclasses.replace(pm, grasps={side: error @ grasp for side, grasp in pm.grasps.items()})
