"""The inference API the policy service calls: load a checkpoint, predict action chunks, and
turn a stream of chunks into one action per control step.

    policy = Policy.load("checkpoints/grasp_cup", device="auto")
    obs_cfg = policy.observation_config            # shared.observation.ObservationConfig
    selector = make_action_selector("ensemble", policy.chunk_size)   # or "chunk"
    every control step (1 / policy.fps s):
        obs = build_observation(obs_cfg, rgb, K, T_world_camera, q, palm_poses, T_m, kinematics)
        if selector.needs_chunk():
            selector.add_chunk(policy.predict(obs))  # (chunk, d) in action_vector space
        vec = selector.next_action()                # (d,)
        target = action_from_vector(obs_cfg, vec, T_m, current_action)

Normalisation happens inside ``predict``: it takes exactly what ``build_observation`` returns
and returns vectors in the space of ``action_vector``. A bad observation raises
``ObservationError``, a non-finite prediction ``NonFinitePrediction`` (the service then holds
the robot and fails the run).
"""

from __future__ import annotations

import math
from collections import deque
from pathlib import Path

import numpy as np
import torch

from shared.errors import OfaError

from .checkpoint import Checkpoint, check_observation, read_checkpoint
from .config import ObservationSettings, PolicyConfig
from .model import resolve_device


class PolicyError(OfaError):
    code = "policy_error"


class ObservationError(PolicyError):
    code = "bad_observation"


class NonFinitePrediction(PolicyError):
    code = "nan_prediction"


class Policy:
    """A loaded policy. ``predict`` is single-threaded: use one instance per thread."""

    def __init__(self, checkpoint: Checkpoint, device: str | torch.device = "auto"):
        self.checkpoint = checkpoint
        self.device = resolve_device(device) if isinstance(device, str) else device
        self.model = checkpoint.build_model(self.device)
        self.checkpoint.weights = None      # the model holds them now

    @classmethod
    def load(cls, path: str | Path, device: str = "auto", expected_observation=None,
             threads: int | None = None) -> "Policy":
        """Load ``path`` (a checkpoint directory). With ``expected_observation`` (an
        ObservationConfig or ObservationSettings), a checkpoint trained on another layout
        raises ``LayoutMismatch`` here rather than producing nonsense at run time.

        ``threads`` sets torch's intra-op threads *for the whole process* (None leaves them).
        Use 1 in a service that shares the CPU with others (the sim, perception): on 2 cores
        with one other busy process, 2 threads took 93 ms per chunk and 1 thread 9 ms."""
        if threads is not None:
            torch.set_num_threads(threads)
        checkpoint = read_checkpoint(path)
        if expected_observation is not None:
            check_observation(checkpoint, expected_observation)
        return cls(checkpoint, device)

    # -- what the service needs to know

    @property
    def config(self) -> PolicyConfig:
        return self.checkpoint.config

    @property
    def method(self) -> str:
        return self.config.method

    @property
    def chunk_size(self) -> int:
        return self.config.chunk_size

    @property
    def fps(self) -> float:
        return self.checkpoint.fps

    @property
    def demonstration_s(self) -> float | None:
        """Mean length (s) of the training demonstrations' part the policy runs (the
        manipulation for OFA, the whole episode for ACT), from the checkpoint's provenance."""
        p = self.checkpoint.provenance
        frames, episodes = p.get("train_frames"), len((p.get("episodes") or {}).get("train", []))
        return frames / episodes / self.fps if frames and episodes else None

    @property
    def start(self) -> str:
        """``pre_manipulation``: run from T_m (OFA variants); ``initial``: from the initial pose (ACT)."""
        return self.config.start

    @property
    def observation_settings(self) -> ObservationSettings:
        return self.config.observation

    @property
    def observation_config(self):
        """The ``shared.observation.ObservationConfig`` to build observations with."""
        return self.config.observation.to_observation_config()

    @property
    def action_dim(self) -> int:
        return self.checkpoint.layout.action_dim

    # -- prediction

    def predict(self, observation: dict) -> np.ndarray:
        """``{"images": uint8 (n, H, W, 3), "state": (d_s,)}`` → float32 (chunk, d_a)."""
        images, state = self._validated(observation)
        with torch.inference_mode():
            chunk = self.model.predict(images[None].to(self.device), state[None].to(self.device))[0]
        chunk = chunk.float().cpu().numpy()
        if not np.isfinite(chunk).all():
            raise NonFinitePrediction(f"policy {self.method} predicted non-finite actions "
                                      f"({int((~np.isfinite(chunk)).sum())} values)")
        return chunk

    def _validated(self, observation: dict) -> tuple[torch.Tensor, torch.Tensor]:
        layout = self.checkpoint.layout
        try:
            images, state = observation["images"], observation["state"]
        except (KeyError, TypeError) as exc:
            raise ObservationError("an observation is a dict with 'images' and 'state'") from exc
        images, state = np.asarray(images), np.asarray(state)
        want_images = (layout.n_images, *layout.image_size, 3)
        if images.dtype != np.uint8 or images.shape != want_images:
            raise ObservationError(f"observation images {images.dtype}{tuple(images.shape)}, the "
                                   f"checkpoint expects uint8{want_images}")
        if state.shape != (layout.state_dim,):
            raise ObservationError(f"observation state {tuple(state.shape)}, the checkpoint "
                                   f"expects ({layout.state_dim},)")
        if not np.isfinite(state).all():
            raise ObservationError("observation state is not finite")
        return torch.from_numpy(np.ascontiguousarray(images)), torch.from_numpy(state.astype(np.float32))


# ------------------------------------------------------------------ chunks → actions


class ChunkExecutor:
    """Plain action chunking: execute the first ``n_action_steps`` of a chunk open-loop, then
    ask for a new one."""

    def __init__(self, chunk_size: int, n_action_steps: int | None = None):
        self.n_action_steps = chunk_size if n_action_steps is None else n_action_steps
        if not 1 <= self.n_action_steps <= chunk_size:
            raise ValueError(f"n_action_steps must be in 1..{chunk_size}")
        self._queue: deque[np.ndarray] = deque()

    def reset(self) -> None:
        self._queue.clear()

    def needs_chunk(self) -> bool:
        return not self._queue

    def add_chunk(self, chunk: np.ndarray) -> None:
        self._queue.extend(np.array(chunk[: self.n_action_steps], dtype=np.float32))

    def next_action(self) -> np.ndarray:
        if not self._queue:
            raise PolicyError("no action left: add a chunk first")
        return self._queue.popleft()


class TemporalEnsembler:
    """ACT's temporal ensembling: a chunk is predicted every step, and the action for step t
    is the average of every stored chunk's prediction for t, weighted exp(-m·i) with i = 0 for
    the oldest chunk (so with m > 0 older predictions weigh more, smoothing the motion; m < 0
    favours the newest). ACT uses m = 0.01."""

    def __init__(self, chunk_size: int, m: float = 0.01):
        self.chunk_size, self.m = chunk_size, float(m)
        self._chunks: deque[tuple[int, np.ndarray]] = deque()   # (step added, chunk)
        self._step = 0

    def reset(self) -> None:
        self._chunks.clear()
        self._step = 0

    def needs_chunk(self) -> bool:
        return True

    def add_chunk(self, chunk: np.ndarray) -> None:
        chunk = np.array(chunk, dtype=np.float32)
        if len(chunk) < 1:
            raise ValueError("an empty chunk")
        self._chunks.append((self._step, chunk))

    def next_action(self) -> np.ndarray:
        step = self._step
        predictions = [chunk[step - added] for added, chunk in self._chunks if step - added < len(chunk)]
        if not predictions:
            raise PolicyError("no chunk covers this step: add a chunk first")
        weights = np.exp(-self.m * np.arange(len(predictions)))
        action = np.tensordot(weights / weights.sum(), np.stack(predictions), axes=1)
        self._step += 1
        while self._chunks and self._step - self._chunks[0][0] >= len(self._chunks[0][1]):
            self._chunks.popleft()
        return action.astype(np.float32)


def make_action_selector(kind: str, chunk_size: int, *, n_action_steps: int | None = None,
                         ensemble_m: float = 0.01):
    """``chunk`` → ChunkExecutor, ``ensemble`` → TemporalEnsembler (same interface:
    reset / needs_chunk / add_chunk / next_action)."""
    if kind == "chunk":
        return ChunkExecutor(chunk_size, n_action_steps)
    if kind == "ensemble":
        if not math.isfinite(ensemble_m):
            raise ValueError("ensemble_m must be finite")
        return TemporalEnsembler(chunk_size, ensemble_m)
    raise ValueError(f"unknown action selector {kind!r}; use 'chunk' or 'ensemble'")
