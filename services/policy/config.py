"""Policy configurations: one dataclass tree per method, built by ``make_config``.

The five methods of the paper's Table 1 are *configurations of one model code path* (the
CVAE of ``model.py``), in the spirit of LeRobot's policy configs: they differ only in what
the observation is (hand-focus crop or the full image; proprioception and actions relative
to the pre-manipulation pose T_m or absolute) and in which part of each demonstration is
learned (the manipulation phase that starts at T_m, or the whole trajectory from the initial
pose).

| method                 | image      | proprio / actions | trained on          | run starts at |
|------------------------|------------|-------------------|---------------------|---------------|
| `ofa`                  | hand focus | relative to T_m   | manipulation phase  | T_m           |
| `ofa-no-rel`           | hand focus | absolute          | manipulation phase  | T_m           |
| `ofa-no-focus`         | full       | relative to T_m   | manipulation phase  | T_m           |
| `ofa-no-rel-no-focus`  | full       | absolute          | manipulation phase  | T_m           |
| `act`                  | full       | absolute          | both phases         | initial pose  |

Everything the paper leaves open (chunk size, η, crop size, learning rate, training length)
is a field here, with the reasoning in docs/policy.md. Configs are frozen and serialise to
plain JSON (``to_dict``/``from_dict``) for the checkpoint's ``config.json``.
"""

from __future__ import annotations

import dataclasses
import typing
from dataclasses import dataclass, field

ARRIVAL, MANIPULATION = 0, 1          # values of the dataset's per-frame `phase`
START_PRE_MANIPULATION = "pre_manipulation"
START_INITIAL = "initial"


def _freeze_lists(config) -> None:
    """Lists (from JSON or a CLI) become tuples, so that configs compare and hash by value."""
    for f in dataclasses.fields(config):
        value = getattr(config, f.name)
        if isinstance(value, list):
            object.__setattr__(config, f.name, tuple(value))


@dataclass(frozen=True)
class ObservationSettings:
    """What ``shared.observation.ObservationConfig`` is built from (same field names)."""

    focus: bool = True                  # hand-focus crop (True) or the full head image
    relative: bool = True               # proprio/actions relative to T_m (True) or absolute
    sides: tuple[str, ...] | None = None  # hands the task uses; None: from the dataset metadata
    crop_size: int = 96                 # px, the square hand-focus crop (one per side)
    full_image_size: tuple[int, int] = (192, 108)  # (W, H) px: the 640x360 head image, 16:9
    enlarge: float = 2.0                # the hand's box is enlarged 2x (paper §3.4)

    def __post_init__(self):
        _freeze_lists(self)
        if self.sides is not None:      # canonical order, as shared.observation keeps them
            order = ("left", "right")
            if not self.sides or not set(self.sides) <= set(order) or len(set(self.sides)) != len(self.sides):
                raise ValueError(f"sides must be distinct names among {order}, got {self.sides!r}")
            object.__setattr__(self, "sides", tuple(s for s in order if s in self.sides))

    def with_sides(self, sides) -> "ObservationSettings":
        return dataclasses.replace(self, sides=tuple(sides))

    def to_observation_config(self):
        """The shared observation builder's config (imported lazily: it pulls in kinematics)."""
        from shared.observation import ObservationConfig

        if self.sides is None:
            raise ValueError("observation sides are unresolved; take them from the dataset first")
        return ObservationConfig(focus=self.focus, relative=self.relative, sides=tuple(self.sides),
                                 crop_size=self.crop_size,
                                 full_image_size=tuple(self.full_image_size),
                                 enlarge=self.enlarge)


@dataclass(frozen=True)
class ModelConfig:
    """The CVAE's size, chosen for ≤ 10 ms per chunk on a 2-core CPU (docs/policy.md)."""

    backbone_channels: tuple[int, ...] = (32, 64, 128, 128)  # stem, then one stride-2 block each
    d_model: int = 128
    n_heads: int = 4
    ffn_dim: int = 512
    n_encoder_layers: int = 3           # over [z, proprio, image tokens]
    n_decoder_layers: int = 3           # one query per chunk step; every layer is used
    n_vae_encoder_layers: int = 2       # over [CLS, proprio, action chunk], training only
    latent_dim: int = 32
    dropout: float = 0.1

    def __post_init__(self):
        _freeze_lists(self)


@dataclass(frozen=True)
class AugmentConfig:
    """Image augmentation in training only, identical for every method (so the ablations
    compare observations, not augmentation). No flips: they mirror left and right and break
    the image ↔ action geometry; shifts stay small because in the full image the object's
    pixel position is what tells an absolute policy where to go."""

    enabled: bool = True
    max_shift: float = 0.04             # fraction of the image side, random translation
    max_scale: float = 0.05             # ± relative zoom (the crop's size follows hand depth)
    brightness: float = 0.25            # ± multiplicative
    contrast: float = 0.25
    saturation: float = 0.25


@dataclass(frozen=True)
class TrainConfig:
    steps: int = 3000                   # ~11 min on 2 idle cores; success vs steps: docs/policy.md
    batch_size: int = 32
    lr: float = 3e-4                    # from scratch, small model: far above ACT's 1e-5
    weight_decay: float = 1e-4
    warmup_steps: int = 200
    min_lr_ratio: float = 0.1           # cosine decay to lr * this
    grad_clip: float = 10.0
    kl_weight: float = 10.0             # η of Eq. 2 (ACT's value)
    val_episodes: int = 3               # held-out episodes (taken beyond --demos when possible)
    val_every: int = 250
    save_every: int = 500
    log_every: int = 50
    seed: int = 0
    std_floor: float = 1e-2             # per-dimension std is clipped to this (as ACT does)


@dataclass(frozen=True)
class PolicyConfig:
    method: str
    observation: ObservationSettings = field(default_factory=ObservationSettings)
    phases: tuple[int, ...] = (MANIPULATION,)   # which frames are training samples
    start: str = START_PRE_MANIPULATION          # where the run-time loop begins
    chunk_size: int = 20                         # 1.33 s at 15 fps
    model: ModelConfig = field(default_factory=ModelConfig)
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    train: TrainConfig = field(default_factory=TrainConfig)

    def __post_init__(self):
        _freeze_lists(self)
        if self.chunk_size < 1:
            raise ValueError("chunk_size must be ≥ 1")
        if not set(self.phases) <= {ARRIVAL, MANIPULATION} or not self.phases:
            raise ValueError(f"phases must be a non-empty subset of (0, 1), got {self.phases}")
        if self.start not in (START_PRE_MANIPULATION, START_INITIAL):
            raise ValueError(f"start must be {START_PRE_MANIPULATION!r} or {START_INITIAL!r}")
        if self.model.d_model % self.model.n_heads:
            raise ValueError("d_model must be a multiple of n_heads")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> "PolicyConfig":
        return _from_dict(cls, data, "config")


# ACT's published chunk is 100 steps at 50 Hz: 2 s of motion. At our 15 fps that is 30 steps.
ACT_CHUNK_SIZE = 30


def _method(focus: bool, relative: bool, whole_trajectory: bool = False) -> dict:
    return {
        "observation": ObservationSettings(focus=focus, relative=relative),
        "phases": (ARRIVAL, MANIPULATION) if whole_trajectory else (MANIPULATION,),
        "start": START_INITIAL if whole_trajectory else START_PRE_MANIPULATION,
        # the baseline keeps its own published horizon; the OFA variants the manipulation's (docs/policy.md)
        **({"chunk_size": ACT_CHUNK_SIZE} if whole_trajectory else {}),
    }


METHODS: dict[str, dict] = {
    "ofa": _method(focus=True, relative=True),
    "ofa-no-rel": _method(focus=True, relative=False),
    "ofa-no-focus": _method(focus=False, relative=True),
    "ofa-no-rel-no-focus": _method(focus=False, relative=False),
    "act": _method(focus=False, relative=False, whole_trajectory=True),
}
SECTIONS = ("observation", "model", "augment", "train")


def make_config(method: str, **overrides) -> PolicyConfig:
    """The configuration of ``method`` with ``overrides`` applied.

    An override key is a top-level field (``chunk_size``), a dotted ``section.field``
    (``**{"train.lr": 1e-4}``), or a bare field name that exists in exactly one section
    (``steps=100``, ``d_model=64``). Unknown or ambiguous keys raise ``ValueError``.
    """
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; known: {', '.join(METHODS)}")
    top: dict = {"method": method, **METHODS[method]}
    sections: dict[str, dict] = {name: {} for name in SECTIONS}
    for key, value in overrides.items():
        section, name = _resolve_override(key)
        if section is None:
            top[name] = value
        else:
            sections[section][name] = value
    base = PolicyConfig(**{k: v for k, v in top.items() if k not in SECTIONS})
    for name in SECTIONS:
        current = top.get(name, getattr(base, name))
        top[name] = dataclasses.replace(current, **sections[name])
    return PolicyConfig(**top)


def _resolve_override(key: str) -> tuple[str | None, str]:
    top_fields = {f.name for f in dataclasses.fields(PolicyConfig)} - set(SECTIONS) - {"method"}
    if "." in key:
        section, name = key.split(".", 1)
        if section not in SECTIONS or name not in _field_names(section):
            raise ValueError(f"unknown config key {key!r}")
        return section, name
    if key in top_fields:
        return None, key
    owners = [s for s in SECTIONS if key in _field_names(s)]
    if len(owners) != 1:
        reason = "ambiguous" if owners else "unknown"
        raise ValueError(f"{reason} config key {key!r}; use section.field "
                         f"({', '.join(SECTIONS)})")
    return owners[0], key


def _field_names(section: str) -> set[str]:
    cls = typing.get_type_hints(PolicyConfig)[section]
    return {f.name for f in dataclasses.fields(cls)}


def _from_dict(cls, data: dict, where: str):
    """Rebuild a (nested, frozen) config dataclass from its ``asdict`` form, strictly."""
    if not isinstance(data, dict):
        raise ValueError(f"{where}: expected an object, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = set(data) - names
    if unknown:
        raise ValueError(f"{where}: unknown keys {sorted(unknown)}")
    values = {}
    for name, value in data.items():
        kind = hints[name]
        if dataclasses.is_dataclass(kind):
            value = _from_dict(kind, value, f"{where}.{name}")
        values[name] = value
    return cls(**values)
