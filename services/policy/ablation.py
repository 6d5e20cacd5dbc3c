"""Image ablations: does a checkpoint use its image?

A policy that reaches the same success with its images replaced does not look: its actions come
from the proprioception and the pre-manipulation pose alone. ``ofa eval --image-ablation KIND``
runs the policy service with one of

- ``grey``: every image the policy receives is constant mid grey;
- ``shuffle``: every image comes from another episode — the image the policy received at the
  same chunk of the run before (its last one, once that run ran out), so the images look real
  and move like a run's but show another scene. The first run after start-up has no run before
  it: it sees its own images and only donates them (``ofa eval`` runs it unscored).

The ablation sits between the observation and the model (``apply``), so what the model sees —
and what the policy logs as its crop — is the ablated image; the proprioception is untouched.
"""

from __future__ import annotations

import numpy as np

IMAGE_ABLATIONS = ("none", "grey", "shuffle")
IMAGES_SEEN = {"none": "camera", "grey": "grey", "shuffle": "another episode's"}   # a run's reply says which
GREY = 128


class ImageAblation:
    def __init__(self, kind: str = "none"):
        if kind not in IMAGE_ABLATIONS:
            raise ValueError(f"image ablation must be one of {', '.join(IMAGE_ABLATIONS)}, got {kind!r}")
        self.kind = kind
        self._donor: list[np.ndarray] = []     # the previous run's images, by chunk
        self._current: list[np.ndarray] = []   # this run's, the next run's donor
        self.ablated = False                   # whether the current run's images are replaced

    @property
    def images_seen(self) -> str:
        """What the model saw in the current run: its camera's images, or the ablation's."""
        return IMAGES_SEEN[self.kind if self.ablated else "none"]

    @property
    def has_donor(self) -> bool:
        return bool(self._donor)

    def begin_run(self) -> None:
        """A new run starts: the run before becomes the donor of its images (shuffle)."""
        if self._current:
            self._donor, self._current = self._current, []
        self.ablated = self.kind == "grey" or (self.kind == "shuffle" and bool(self._donor))

    def apply(self, observation: dict) -> dict:
        """The observation the model receives: ``observation`` with its images replaced."""
        if self.kind == "none":
            return observation
        images = np.asarray(observation["images"])
        if self.kind == "grey":
            replaced = np.full_like(images, GREY)
        else:
            self._current.append(images.copy())
            if not self._donor:   # the first run: nothing to take images from, it only donates
                return observation
            replaced = self._donor[min(len(self._current) - 1, len(self._donor) - 1)]
            if replaced.shape != images.shape:
                raise RuntimeError(f"shuffle ablation: the donor's images are {replaced.shape}, "
                                   f"the policy's {images.shape}")
        return {**observation, "images": replaced}
