"""Learned open-vocabulary locate backends behind one interface, weights from a local folder.

The embedded default (tabletop segmentation + CAD matching, core.py) needs no weights. A
learned backend turns (RGB, text query) into candidate masks with scores; the pose stage then
runs on the mask's depth points exactly as for a geometric segment (`locate_with_backend`).

A backend folder holds `backend.json` and the weights:

    {"kind": "owlv2_sam", "detector": "owlv2", "segmenter": "sam"}   # transformers models
    {"kind": "torchscript", "model": "segmenter.pt"}                   # a scripted module

- `owlv2_sam`: OWLv2 (`Owlv2ForObjectDetection` + `Owlv2Processor`, in `detector/`) boxes the
  text query, SAM or MobileSAM (`SamModel` + `SamProcessor`, in `segmenter/`) turns the best
  boxes into masks. Needs the `transformers` package and the weights saved with
  `save_pretrained` (no hub access at run time: `local_files_only=True`).
- `torchscript`: a TorchScript module `forward(image (1, 3, H, W) float in [0, 1],
  query (1, L) int64 byte codes) -> (masks (1, K, H, W) logits, scores (1, K))`.

`load_backend(folder)` fails with `BackendUnavailable` (code `backend_unavailable`) naming what
is missing: the folder, `backend.json`, the weight files, or the `transformers` package.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np

from shared.errors import OfaError


class BackendUnavailable(OfaError):
    code = "backend_unavailable"


@dataclass
class MaskProposal:
    mask: np.ndarray        # (h, w) bool
    score: float            # the backend's own score in [0, 1]
    label: str


class LocateBackend(Protocol):
    name: str

    def propose(self, rgb: np.ndarray, query: str, max_proposals: int = 3) -> list[MaskProposal]:
        """Candidate masks of `query` in the image, best first."""


def _need(path: Path, what: str) -> Path:
    if not path.exists():
        raise BackendUnavailable(f"{what} not found: {path}", path=str(path))
    return path


def load_backend(folder: str | Path) -> LocateBackend:
    """The backend described by `folder/backend.json` (see the module doc)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise BackendUnavailable(
            f"no backend folder {folder}: put the weights there (see services/perception/backends.py "
            "for the layout) or use the embedded geometric locator", path=str(folder))
    spec_path = _need(folder / "backend.json", "backend description")
    try:
        spec = json.loads(spec_path.read_text())
    except json.JSONDecodeError as error:
        raise BackendUnavailable(f"{spec_path} is not valid JSON: {error}") from None
    kind = spec.get("kind")
    if kind == "torchscript":
        return TorchScriptBackend(_need(folder / spec.get("model", "segmenter.pt"), "TorchScript model"))
    if kind == "owlv2_sam":
        return OwlSamBackend(folder / spec.get("detector", "detector"), folder / spec.get("segmenter", "segmenter"))
    raise BackendUnavailable(f"{spec_path}: unknown backend kind {kind!r}; kinds: torchscript, owlv2_sam")


def _query_codes(query: str, length: int = 32) -> np.ndarray:
    codes = np.zeros(length, dtype=np.int64)
    data = query.lower().encode()[:length]
    codes[: len(data)] = list(data)
    return codes


class TorchScriptBackend:
    """A scripted mask model (see the module doc for its signature)."""

    name = "torchscript"

    def __init__(self, path: Path):
        import torch

        self._torch = torch
        try:
            self.module = torch.jit.load(str(path), map_location="cpu").eval()
        except Exception as error:  # a corrupt or foreign file
            raise BackendUnavailable(f"cannot load the TorchScript model {path}: {error}") from None

    def propose(self, rgb: np.ndarray, query: str, max_proposals: int = 3) -> list[MaskProposal]:
        torch = self._torch
        image = torch.from_numpy(np.ascontiguousarray(rgb)).permute(2, 0, 1)[None].float() / 255.0
        codes = torch.from_numpy(_query_codes(query))[None]
        with torch.no_grad():
            masks, scores = self.module(image, codes)
        masks = masks[0].numpy() > 0
        scores = torch.sigmoid(scores[0]).numpy()
        order = np.argsort(-scores)[:max_proposals]
        return [MaskProposal(masks[k], float(scores[k]), query) for k in order if masks[k].any()]


class OwlSamBackend:
    """OWLv2 boxes the query, SAM segments the boxes (transformers, local weights only)."""

    name = "owlv2_sam"

    def __init__(self, detector_dir: Path, segmenter_dir: Path):
        try:
            import transformers
        except ImportError:
            raise BackendUnavailable("the owlv2_sam backend needs the `transformers` package "
                                     "(pip install transformers)") from None
        for folder, what in ((detector_dir, "OWLv2 detector"), (segmenter_dir, "SAM segmenter")):
            _need(folder, f"{what} weights folder")
            if not any(folder.glob("*.safetensors")) and not any(folder.glob("*.bin")):
                raise BackendUnavailable(f"no {what} weights (*.safetensors) in {folder}", path=str(folder))
        load = {"local_files_only": True}
        self.detector = transformers.Owlv2ForObjectDetection.from_pretrained(detector_dir, **load).eval()
        self.detector_processor = transformers.Owlv2Processor.from_pretrained(detector_dir, **load)
        self.segmenter = transformers.SamModel.from_pretrained(segmenter_dir, **load).eval()
        self.segmenter_processor = transformers.SamProcessor.from_pretrained(segmenter_dir, **load)

    def propose(self, rgb: np.ndarray, query: str, max_proposals: int = 3) -> list[MaskProposal]:
        import torch

        h, w = rgb.shape[:2]
        inputs = self.detector_processor(text=[[f"a photo of a {query}"]], images=rgb, return_tensors="pt")
        with torch.no_grad():
            outputs = self.detector(**inputs)
        side = max(h, w)  # OWLv2 pads to a square
        found = self.detector_processor.post_process_object_detection(
            outputs, threshold=0.0, target_sizes=torch.tensor([[side, side]]))[0]
        order = torch.argsort(found["scores"], descending=True)[:max_proposals]
        proposals = []
        for k in order.tolist():
            box = found["boxes"][k].clamp(min=0).tolist()
            seg_in = self.segmenter_processor(rgb, input_boxes=[[box]], return_tensors="pt")
            with torch.no_grad():
                seg_out = self.segmenter(**seg_in, multimask_output=False)
            masks = self.segmenter_processor.image_processor.post_process_masks(
                seg_out.pred_masks, seg_in["original_sizes"], seg_in["reshaped_input_sizes"])[0]
            proposals.append(MaskProposal(masks[0, 0].numpy().astype(bool), float(found["scores"][k]), query))
        return proposals
