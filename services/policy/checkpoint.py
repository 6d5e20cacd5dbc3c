"""Policy checkpoints: ``model.safetensors`` (learned weights) + ``config.json`` (everything else).

``config.json`` holds the policy configuration (method, observation settings, model size), the
data layout the model was built for, the normalisation statistics, the control rate, the
SHA-256 of the weights file, and the training provenance. Nothing is pickled: weights are
safetensors and the rest is JSON, so loading a checkpoint cannot run code.

``read_checkpoint`` fails with one ``CheckpointError`` (code ``bad_checkpoint``) for every way
a checkpoint can be unusable: missing files, bad JSON, a foreign format or version, weights
that do not match their recorded hash (truncated, replaced), tensors that do not fit the
model the config describes; ``LayoutMismatch`` when it was trained for another observation.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from shared.errors import OfaError

from .config import PolicyConfig
from .model import ActionChunkCVAE, Layout, NormStats

FORMAT, VERSION = "ofa-policy", 1
WEIGHTS_FILE, CONFIG_FILE = "model.safetensors", "config.json"
OBSERVATION_FIELDS = ("focus", "relative", "sides", "crop_size", "full_image_size", "enlarge")


class CheckpointError(OfaError):
    code = "bad_checkpoint"


class LayoutMismatch(CheckpointError):
    """The checkpoint was trained on another observation layout than the caller builds."""

    code = "layout_mismatch"


@dataclass
class Checkpoint:
    config: PolicyConfig
    layout: Layout
    stats: NormStats
    fps: float
    provenance: dict = field(default_factory=dict)
    weights: dict[str, torch.Tensor] | None = None
    path: Path | None = None

    def build_model(self, device: str | torch.device = "cpu") -> ActionChunkCVAE:
        """The model with these weights, in eval mode on ``device``."""
        model = ActionChunkCVAE(self.config.model, self.layout, self.config.chunk_size, self.stats)
        if self.weights is not None:
            _load_weights(model, self.weights, self.path)
        return model.to(device).eval()


def save_checkpoint(path: str | Path, model: ActionChunkCVAE, config: PolicyConfig,
                    stats: NormStats, fps: float, provenance: dict | None = None) -> Path:
    """Write ``path/model.safetensors`` then ``path/config.json`` (each atomically)."""
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    weights = {name: t.detach().to("cpu").contiguous() for name, t in model.state_dict().items()}
    tmp = path / (WEIGHTS_FILE + ".tmp")
    save_file(weights, str(tmp), metadata={"format": FORMAT, "version": str(VERSION)})
    os.chmod(tmp, 0o644)                # safetensors writes 0600; a service may run as another user
    digest = _sha256(tmp)
    os.replace(tmp, path / WEIGHTS_FILE)
    document = {
        "format": FORMAT,
        "version": VERSION,
        "policy": config.to_dict(),
        "layout": model.layout.to_dict(),
        "fps": float(fps),
        "normalization": stats.to_dict(),
        "weights": {"file": WEIGHTS_FILE, "sha256": digest},
        "observation_layout": observation_layout(config),
        "provenance": provenance or {},
    }
    _write_json(path / CONFIG_FILE, document)
    return path


def read_checkpoint(path: str | Path, *, weights: bool = True) -> Checkpoint:
    """Read and validate a checkpoint directory (or its ``config.json``)."""
    path = Path(path)
    if path.name == CONFIG_FILE:
        path = path.parent
    document = _read_config(path)
    try:
        config = PolicyConfig.from_dict(document["policy"])
        layout = Layout.from_dict(document["layout"])
        stats = NormStats.from_dict(document["normalization"])
        fps = float(document["fps"])
        digest = document["weights"]["sha256"]
    except (KeyError, TypeError, ValueError) as exc:
        raise CheckpointError(f"{path / CONFIG_FILE}: invalid checkpoint config ({exc})",
                              path=str(path)) from exc
    _check_stats(stats, layout, path)
    _check_observation_layout(document.get("observation_layout"), config, layout, path)
    checkpoint = Checkpoint(config, layout, stats, fps, document.get("provenance", {}), path=path)
    if weights:
        checkpoint.weights = _read_weights(path / WEIGHTS_FILE, digest)
    return checkpoint


def check_observation(checkpoint: Checkpoint, expected) -> None:
    """Raise ``LayoutMismatch`` unless ``expected`` (an ``ObservationConfig``, an
    ``ObservationSettings`` or a dict with the same fields) is what the checkpoint was
    trained on. Fields ``expected`` does not have (or leaves None) are not compared."""
    trained = checkpoint.config.observation
    differences = []
    for name in OBSERVATION_FIELDS:
        want = expected.get(name) if isinstance(expected, dict) else getattr(expected, name, None)
        if want is None:
            continue
        have = getattr(trained, name)
        if _normalised(want) != _normalised(have):
            differences.append(f"{name}: checkpoint {have!r}, expected {want!r}")
    if differences:
        raise LayoutMismatch(f"checkpoint {checkpoint.path} was trained on another observation "
                             f"layout ({checkpoint.config.method}): " + "; ".join(differences),
                             differences=differences)


def observation_layout(config: PolicyConfig) -> dict | None:
    """What ``shared.observation`` builds for these settings (image shape, state and action
    names), or None while the hands are unresolved."""
    if config.observation.sides is None:
        return None
    return config.observation.to_observation_config().layout()


def _check_observation_layout(recorded: dict | None, config: PolicyConfig, layout: Layout, path: Path) -> None:
    """The model's tensor layout must be what today's observation code builds for the recorded
    settings (it would not be after a change to shared.observation's vectors)."""
    current = observation_layout(config)
    if recorded is None or current is None:
        return
    if current != recorded:
        changed = [k for k in current if current.get(k) != recorded.get(k)]
        raise LayoutMismatch(f"checkpoint {path}: the observation code now builds another layout "
                             f"for {config.method}'s settings ({', '.join(changed)} differ)", changed=changed)
    images = [layout.n_images, *layout.image_size, 3]
    if (current["images"] != images or len(current["state"]) != layout.state_dim
            or len(current["action"]) != layout.action_dim):
        raise LayoutMismatch(f"checkpoint {path}: model layout {layout} does not match its observation "
                             f"settings ({current['images']}, {len(current['state'])} state, "
                             f"{len(current['action'])} action values)")


def _normalised(value):
    if isinstance(value, (list, tuple)):
        return tuple(_normalised(v) for v in value)
    if isinstance(value, float) and value.is_integer():
        return int(value)
    return value


def _read_config(path: Path) -> dict:
    file = path / CONFIG_FILE
    if not file.is_file():
        raise CheckpointError(f"no policy checkpoint at {path} (missing {CONFIG_FILE})", path=str(path))
    try:
        document = json.loads(file.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CheckpointError(f"{file}: corrupt JSON ({exc})", path=str(path)) from exc
    if not isinstance(document, dict) or document.get("format") != FORMAT:
        raise CheckpointError(f"{file}: not an {FORMAT} checkpoint", path=str(path))
    if document.get("version") != VERSION:
        raise CheckpointError(f"{file}: checkpoint format version {document.get('version')!r}, "
                              f"this code reads version {VERSION}", path=str(path))
    return document


def _read_weights(file: Path, digest: str) -> dict[str, torch.Tensor]:
    if not file.is_file():
        raise CheckpointError(f"missing weights file {file}", path=str(file.parent))
    if _sha256(file) != digest:
        raise CheckpointError(f"{file} does not match the hash recorded in {CONFIG_FILE} "
                              "(truncated, corrupt or from another checkpoint)", path=str(file.parent))
    try:
        return load_file(str(file), device="cpu")
    except (SafetensorError, OSError, ValueError) as exc:
        raise CheckpointError(f"{file}: unreadable weights ({exc})", path=str(file.parent)) from exc


def _load_weights(model: ActionChunkCVAE, weights: dict[str, torch.Tensor], path) -> None:
    expected = model.state_dict()
    missing = sorted(set(expected) - set(weights))
    unexpected = sorted(set(weights) - set(expected))
    wrong = sorted(name for name in set(expected) & set(weights)
                   if tuple(expected[name].shape) != tuple(weights[name].shape))
    if missing or unexpected or wrong:
        details = {"missing": missing[:5], "unexpected": unexpected[:5],
                   "wrong_shape": [f"{n}: {tuple(weights[n].shape)} vs {tuple(expected[n].shape)}"
                                   for n in wrong[:5]]}
        raise CheckpointError(f"checkpoint {path}: weights do not fit the model its config "
                              f"describes {details}", path=str(path), **details)
    model.load_state_dict(weights, strict=True)


def _check_stats(stats: NormStats, layout: Layout, path: Path) -> None:
    sizes = {"state_mean": layout.state_dim, "state_std": layout.state_dim,
             "action_mean": layout.action_dim, "action_std": layout.action_dim,
             "image_mean": 3, "image_std": 3}
    for name, size in sizes.items():
        values = getattr(stats, name)
        if len(values) != size:
            raise CheckpointError(f"{path}: normalization {name} has {len(values)} values, "
                                  f"the layout needs {size}", path=str(path))
        if name.endswith("_std") and min(values) <= 0:
            raise CheckpointError(f"{path}: normalization {name} is not positive", path=str(path))


def _sha256(file: Path) -> str:
    h = hashlib.sha256()
    with open(file, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _write_json(file: Path, document: dict) -> None:
    tmp = file.with_name(file.name + ".tmp")
    tmp.write_text(json.dumps(document, indent=2, allow_nan=False) + "\n")
    os.replace(tmp, file)
