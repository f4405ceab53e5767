"""The identity field artifact: per-Gaussian features + a linear classifier to instance ids."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from realm._util import atomic_path, output_set, write_json_atomic
from realm.errors import SceneFormatError
from realm.scene import Cameras, GaussianScene

FIELD_FORMAT = "realm-identity-field"
FIELD_VERSION = 2
FIELD_KINDS = ("labels", "learned")


@dataclass
class IdentityField:
    """Per-Gaussian identity features and the classifier that maps them to global ids 1..K.

    features:   (N, D) float32.
    weight:     (K, D) float32 classifier weight; class k predicts global id k + 1.
    bias:       (K,) float32.
    ids:        per global id a dict ({"id", "gaussians", ...}).
    provenance: scene hash, mask source, config, timings.
    kind:       'labels' (what ``realm field build`` makes: a Gaussian's feature is the one-hot of its
                object, zero when it belongs to none, so a rendered feature is each object's blend weight at
                the pixel) or 'learned' (free features and a trained classifier, as fields of version 1).
    """

    features: Tensor
    weight: Tensor
    bias: Tensor
    ids: list[dict[str, Any]] = field(default_factory=list)
    provenance: dict[str, Any] = field(default_factory=dict)
    kind: str = "learned"

    LABEL_FLOOR = 0.05
    """('labels') A pixel shows an object only when that object's blend weight there is at least this share
    of the pixel's opacity (a pixel covered by Gaussians of no object shows none, not object 1)."""

    def __post_init__(self) -> None:
        assert self.kind in FIELD_KINDS, self.kind
        n, d = self.features.shape
        assert self.weight.ndim == 2 and self.weight.shape[1] == d, (self.weight.shape, d)
        assert self.bias.shape == (self.weight.shape[0],), self.bias.shape

    @property
    def num_gaussians(self) -> int:
        return int(self.features.shape[0])

    @property
    def num_ids(self) -> int:
        return int(self.weight.shape[0])

    @property
    def feature_dim(self) -> int:
        return int(self.features.shape[1])

    def to(self, device: torch.device | str) -> IdentityField:
        return IdentityField(
            self.features.to(device),
            self.weight.to(device),
            self.bias.to(device),
            self.ids,
            self.provenance,
            self.kind,
        )

    # ------------------------------------------------------------------ use
    def classify(self, feats: Tensor) -> Tensor:
        """(..., D) features -> (..., K) logits."""
        return feats @ self.weight.T + self.bias

    def gaussian_logits(self) -> Tensor:
        """(N, K) per-Gaussian logits from each Gaussian's own feature."""
        return self.classify(self.features)

    def pixel_ids(self, features: Tensor, alpha: Tensor, *, min_alpha: float) -> Tensor:
        """(...) int64 id maps from rendered (..., D) features and (...) opacity: the classified argmax,
        0 where the opacity is below ``min_alpha`` and, for a labels field, where no object holds
        :attr:`LABEL_FLOOR` of the opacity. Every id map of realm comes from here."""
        logits = self.classify(features)
        ids = logits.argmax(-1) + 1
        off = alpha < min_alpha
        if self.kind == "labels" and self.num_ids:
            off |= features.max(-1).values < self.LABEL_FLOOR * alpha
        return ids.masked_fill(off, 0)

    def target_probability(self, index: Tensor, target: int) -> Tensor:
        """(L,) how sure the field is that the Gaussians ``index`` belong to object ``target``: the softmax
        of a learned field; for a labels field 1 (labelled ``target``), 0 (labelled another object) or 0.5
        (labelled none: ambiguous or unseen, so the local stage decides it)."""
        feats = self.features[index]
        if self.kind == "labels":
            lab = self.classify(feats).argmax(-1) + 1
            on = (lab == target).to(feats.dtype)
            return torch.where(feats.abs().sum(-1) > 0, on, 0.5)
        return self.classify(feats).softmax(-1)[:, target - 1]

    def gaussian_labels(self) -> Tensor:
        """(N,) int64 global id (1..K) of every Gaussian (argmax of its classified feature), 0 for a
        Gaussian whose feature is zero (one a labels field leaves to no object)."""
        if self.num_ids == 0:
            return torch.zeros(self.num_gaussians, dtype=torch.int64, device=self.features.device)
        lab = self.gaussian_logits().argmax(-1) + 1
        return torch.where(self.features.abs().sum(-1) > 0, lab, torch.zeros_like(lab))

    def render_ids(
        self,
        scene: GaussianScene,
        cameras: Cameras,
        *,
        min_alpha: float = 0.5,
        backend: str = "auto",
    ) -> Tensor:
        """(C, H, W) int64 rendered id maps (0 where the rendered opacity < ``min_alpha``)."""
        from realm.render import render

        assert scene.num_gaussians == self.num_gaussians, (scene.num_gaussians, self.num_gaussians)
        with torch.no_grad():
            out = render(
                scene,
                cameras,
                features=self.features.to(scene.device),
                rgb=False,
                depth="none",
                backend=backend,
            )
            assert out.features is not None
            return self.pixel_ids(out.features, out.alpha[..., 0], min_alpha=min_alpha)

    # ------------------------------------------------------------------ I/O
    def save(self, path: str | Path) -> Path:
        """Write the field as a folder ``path`` holding ``field.json`` and ``tensors.pt``, as one output set
        (:func:`realm._util.output_set`: an earlier field there is replaced whole or kept whole)."""
        path = Path(path)
        tensors = {
            "features": self.features.detach().cpu().contiguous(),
            "weight": self.weight.detach().cpu().contiguous(),
            "bias": self.bias.detach().cpu().contiguous(),
        }
        meta = {
            "format": FIELD_FORMAT,
            "version": FIELD_VERSION,
            "num_gaussians": self.num_gaussians,
            "feature_dim": self.feature_dim,
            "num_ids": self.num_ids,
            "kind": self.kind,
            "ids": self.ids,
            "provenance": self.provenance,
        }
        with output_set(
            path, command="realm field build", replaces=("field.json", "tensors.pt", "checkpoint.pt")
        ) as stage:
            with atomic_path(stage / "tensors.pt") as tmp:
                torch.save(tensors, tmp)
            write_json_atomic(stage / "field.json", meta)
        return path

    @staticmethod
    def load(path: str | Path, *, device: torch.device | str = "cpu") -> IdentityField:
        path = Path(path)
        meta_path, tensor_path = path / "field.json", path / "tensors.pt"
        if not meta_path.is_file() or not tensor_path.is_file():
            raise SceneFormatError(path, "not an identity field (expected field.json and tensors.pt)")
        from realm._limits import read_json

        meta = read_json(meta_path)
        if not isinstance(meta, dict):
            raise SceneFormatError(meta_path, "not an identity field: expected a JSON object")
        if meta.get("format") != FIELD_FORMAT:
            raise SceneFormatError(meta_path, f"format is {meta.get('format')!r}, expected {FIELD_FORMAT!r}")
        version, count = meta.get("version", 0), meta.get("num_gaussians")
        if not isinstance(version, int) or not isinstance(count, int) or count < 0:
            raise SceneFormatError(meta_path, "'version' and 'num_gaussians' must be non-negative integers")
        if version > FIELD_VERSION:
            raise SceneFormatError(
                meta_path, f"field version {meta['version']} is newer than this realm ({FIELD_VERSION})"
            )
        try:
            t = torch.load(tensor_path, map_location=device, weights_only=True)
        except Exception as e:  # noqa: BLE001 - any unpickling failure is a format problem
            raise SceneFormatError(tensor_path, f"unreadable tensors ({type(e).__name__})") from None
        keys = ("features", "weight", "bias")
        if not isinstance(t, dict) or not all(isinstance(t.get(k), torch.Tensor) for k in keys):
            raise SceneFormatError(tensor_path, f"expected a dict of tensors {', '.join(keys)}")
        feat, weight, bias = (t[k] for k in keys)
        if (
            feat.ndim != 2
            or weight.ndim != 2
            or bias.ndim != 1
            or weight.shape[1] != feat.shape[1]
            or bias.shape[0] != weight.shape[0]
        ):
            shapes = " ".join(f"{k}{tuple(t[k].shape)}" for k in keys)
            raise SceneFormatError(tensor_path, f"inconsistent tensor shapes: {shapes}")
        if not all(bool(torch.isfinite(x).all()) for x in (feat, weight, bias)):
            raise SceneFormatError(tensor_path, "holds non-finite values (NaN or Inf)")
        ids = meta.get("ids", [])
        prov = meta.get("provenance", {})
        if not isinstance(ids, list) or not isinstance(prov, dict):
            raise SceneFormatError(meta_path, "'ids' must be a list and 'provenance' an object")
        kind = meta.get("kind", "learned")
        if kind not in FIELD_KINDS:
            raise SceneFormatError(meta_path, f"'kind' is {kind!r}, expected one of {', '.join(FIELD_KINDS)}")
        f = IdentityField(feat, weight, bias, ids, prov, kind)
        if f.num_gaussians != count:
            raise SceneFormatError(tensor_path, f"holds {f.num_gaussians} features, field.json says {count}")
        return f

    def check_scene(self, scene: GaussianScene, *, source: str | Path = "field") -> None:
        """Raise a clear error when the field was built for a scene with another Gaussian count."""
        if scene.num_gaussians != self.num_gaussians:
            raise SceneFormatError(
                source, f"field has {self.num_gaussians} Gaussians but the scene has {scene.num_gaussians}"
            )


def label_purity(labels: np.ndarray, gt: np.ndarray) -> float:
    """Share of Gaussians whose predicted label's majority ground-truth id equals their own GT id."""
    labels, gt = np.asarray(labels), np.asarray(gt)
    if labels.size == 0:
        return 0.0
    total = 0
    for lab in np.unique(labels):
        sel = gt[labels == lab]
        total += np.bincount(sel - sel.min()).max()
    return float(total / labels.size)


def best_match_iou(
    pred_maps: list[np.ndarray], gt_maps: list[np.ndarray], gt_ids: list[int] | None = None
) -> dict[int, float]:
    """Per ground-truth id: the best IoU of any predicted id, pixels pooled over all views.

    Maps are (H, W) int; 0 in the ground truth is ignored (empty); a pixel predicted 0 matches nothing.
    """
    inter: dict[tuple[int, int], int] = {}
    gt_area: dict[int, int] = {}
    pred_area: dict[int, int] = {}
    for p, g in zip(pred_maps, gt_maps, strict=True):
        assert p.shape == g.shape, (p.shape, g.shape)
        p, g = p.astype(np.int64).ravel(), g.astype(np.int64).ravel()
        for k, c in zip(*np.unique(g, return_counts=True), strict=True):
            gt_area[int(k)] = gt_area.get(int(k), 0) + int(c)
        for k, c in zip(*np.unique(p, return_counts=True), strict=True):
            pred_area[int(k)] = pred_area.get(int(k), 0) + int(c)
        both = (g > 0) & (p > 0)
        pairs = g[both] * (1 << 32) + p[both]
        for k, c in zip(*np.unique(pairs, return_counts=True), strict=True):
            key = (int(k >> 32), int(k & 0xFFFFFFFF))
            inter[key] = inter.get(key, 0) + int(c)
    wanted = [k for k in gt_area if k > 0] if gt_ids is None else gt_ids
    out = {}
    for gid in map(int, wanted):
        best = 0.0
        for (g_id, p_id), i in inter.items():
            if g_id == gid:
                best = max(best, i / (gt_area[g_id] + pred_area[p_id] - i))
        out[int(gid)] = best
    return out
