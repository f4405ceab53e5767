"""The viewer's state machine, free of any GUI: the selection, the pending (previewed) edits, saving.

Everything the panels do goes through :class:`ViewerState`, so it can be tested without a browser.
The selection is a per-Gaussian mask over the ORIGINAL scene. Edits are queued as
:class:`PendingEdit` and composed into one preview :class:`realm.edit.EditResult`; nothing is written
until :meth:`ViewerState.save`, which goes through :func:`realm.edit.write_edit` (untouched Gaussians
bit-identical, files written atomically).
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import torch
from torch import Tensor

from realm.edit import EditResult, RecolourParser, RecolourSpec, recolour, remove, write_edit
from realm.errors import ConfigError
from realm.scene import Cameras, GaussianScene

EditOp = Literal["remove", "recolour", "style"]
SELECTION_PLY = "selection.ply"


@dataclass(frozen=True)
class PendingEdit:
    """One previewed, not yet saved, edit of the Gaussians selected when it was asked for."""

    op: EditOp
    """'remove', 'recolour' (to ``rgb``) or 'style' (a text instruction such as 'make it gold')."""
    mask: Tensor
    """(N,) bool over the original scene: the Gaussians the edit applies to."""
    rgb: tuple[float, float, float] | None = None
    """Recolour: the new base colour, sRGB in [0, 1]."""
    instruction: str | None = None
    """Style: the instruction text."""


@dataclass
class ViewerState:
    """Selection + pending edits of one scene, shared by every browser tab (thread-safe).

    ``segments``: optional (N,) int64 segment id per Gaussian (the identity field's labels or the
    scene's instance ids); clicks select whole segments. Ids <= 0 are "nothing".
    """

    original: GaussianScene
    segments: Tensor | None = None
    parser: RecolourParser | None = None
    selection: Tensor = field(init=False)
    edits: list[PendingEdit] = field(init=False, default_factory=list)
    version: int = field(init=False, default=0)
    """Bumped on every change; render loops redraw when it moves."""
    _preview: EditResult | None = field(init=False, default=None)
    _lock: threading.RLock = field(init=False, default_factory=threading.RLock)

    def __post_init__(self) -> None:
        n = len(self.original)
        self.selection = torch.zeros(n, dtype=torch.bool)
        if self.segments is not None:
            self.segments = torch.as_tensor(self.segments).detach().cpu().long().reshape(-1)
            if self.segments.shape != (n,):
                raise ConfigError(f"segments have shape {tuple(self.segments.shape)}, the scene has {n}")

    # ------------------------------------------------------------------ selection
    def _changed(self) -> None:
        self.version += 1

    def selected_segments(self) -> list[int]:
        """Segment ids every one of whose Gaussians is selected."""
        if self.segments is None:
            return []
        with self._lock:
            ids = torch.unique(self.segments[self.selection])
            return [int(i) for i in ids if i > 0 and bool(self.selection[self.segments == i].all())]

    def click(self, segment: int, *, add: bool = False) -> None:
        """A click on ``segment``: a plain click selects it alone, a shift-click (``add``) adds it, and
        a click on an already selected segment removes it from the selection. A click on nothing
        (``segment <= 0``) clears the selection unless ``add``."""
        with self._lock:
            if segment <= 0 or self.segments is None:
                if not add:
                    self.selection = torch.zeros_like(self.selection)
                    self._changed()
                return
            seg = self.segments == segment
            if bool(self.selection[seg].all()):
                self.selection = self.selection & ~seg
            elif add:
                self.selection = self.selection | seg
            else:
                self.selection = seg.clone()
            self._changed()

    def select(self, mask: Tensor, *, add: bool = False) -> None:
        """Select the Gaussians of ``mask`` (N,) bool (a query answer, a box), or add them."""
        mask = torch.as_tensor(mask).detach().cpu().bool()
        if mask.shape != self.selection.shape:
            raise ConfigError(
                f"selection mask has shape {tuple(mask.shape)}, expected {tuple(self.selection.shape)}"
            )
        with self._lock:
            self.selection = (self.selection | mask) if add else mask.clone()
            self._changed()

    def clear(self) -> None:
        self.select(torch.zeros_like(self.selection))

    # ------------------------------------------------------------------ edits
    def _require_selection(self) -> Tensor:
        if not bool(self.selection.any()):
            raise ConfigError("nothing is selected: ground a query, click an object or drag a box first")
        return self.selection.clone()

    def preview_remove(self) -> None:
        self._push(PendingEdit("remove", self._require_selection()))

    def preview_recolour(self, rgb: tuple[float, float, float]) -> None:
        if len(rgb) != 3 or not all(0.0 <= float(c) <= 1.0 for c in rgb):
            raise ConfigError(f"recolour colour {tuple(rgb)} is not three values in [0, 1]")
        r, g, b = (float(c) for c in rgb)
        self._push(PendingEdit("recolour", self._require_selection(), rgb=(r, g, b)))

    def preview_style(self, instruction: str) -> None:
        if not instruction.strip():
            raise ConfigError("the style instruction is empty (try 'make it gold')")
        self._push(PendingEdit("style", self._require_selection(), instruction=instruction.strip()))

    def _push(self, edit: PendingEdit) -> None:
        with self._lock:
            preview = self._apply(self._preview, edit)  # raises before any state changes
            self.edits.append(edit)
            self._preview = preview
            self._changed()

    def undo(self) -> None:
        """Drop the last pending edit."""
        with self._lock:
            if self.edits:
                self.edits.pop()
                self._preview = self._compose(self.edits)
                self._changed()

    def discard(self) -> None:
        """Drop every pending edit."""
        with self._lock:
            self.edits, self._preview = [], None
            self._changed()

    def _compose(self, edits: list[PendingEdit]) -> EditResult | None:
        out = None
        for e in edits:
            out = self._apply(out, e)
        return out

    def _apply(self, prev: EditResult | None, edit: PendingEdit) -> EditResult:
        scene = prev.scene if prev is not None else self.original
        src = prev.source_index if prev is not None else torch.arange(len(self.original))
        mask = edit.mask[src]  # this edit's Gaussians among the rows still present
        if not bool(mask.any()):
            raise ConfigError(f"{edit.op}: the selected Gaussians were already removed by an earlier edit")
        mask = mask.to(scene.device)
        if edit.op == "remove":
            step = remove(scene, mask)
        elif edit.op == "recolour":
            assert edit.rgb is not None
            step = recolour(scene, mask, RecolourSpec(rgb=edit.rgb, source="colour picker"))
        else:
            assert edit.instruction is not None
            step = recolour(scene, mask, edit.instruction, parser=self.parser)
        if prev is None:
            step.record["steps"] = [dict(step.record)]
            return step
        return _chain(prev, step)

    # ------------------------------------------------------------------ what to draw
    @property
    def preview(self) -> EditResult | None:
        """The pending edits composed into one result (None when there are none)."""
        return self._preview

    def display(self) -> tuple[GaussianScene, Tensor, Tensor | None]:
        """(scene to draw, its (N',) selection mask, its (N',) segment ids or None): the preview when
        edits are pending, else the original scene."""
        with self._lock:
            if self._preview is None:
                return self.original, self.selection.clone(), self.segments
            src = self._preview.source_index
            segs = self.segments[src] if self.segments is not None else None
            return self._preview.scene, self.selection[src], segs

    # ------------------------------------------------------------------ output
    def save(
        self,
        out_dir: str | Path,
        *,
        cameras: Cameras | None,
        extra_record: dict[str, Any] | None = None,
        **write_kw: Any,
    ):
        """Write the composed pending edits with :func:`realm.edit.write_edit` into ``out_dir``;
        returns its :class:`realm.edit.EditOutputs`. The pending edits stay (save again elsewhere)."""
        with self._lock:
            if self._preview is None:
                raise ConfigError("no edit to save: preview a removal or a recolour first")
            result = self._preview
        return write_edit(
            result, out_dir, original=self.original, cameras=cameras, extra_record=extra_record, **write_kw
        )

    def export_selection(self, path: str | Path) -> Path:
        """Write the selected Gaussians of the original scene, in order and bit-identical, as a PLY."""
        from realm.scene import write_ply

        with self._lock:
            sel = self._require_selection()
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        write_ply(
            path, self.original.subset(torch.nonzero(sel).squeeze(1).to(self.original.device)).to("cpu")
        )
        return path


def _chain(prev: EditResult, step: EditResult) -> EditResult:
    """``step`` (an edit of ``prev.scene``) expressed against the original scene of ``prev``."""
    src = prev.source_index[step.source_index]  # no viewer edit adds rows, so every index is >= 0
    modified = prev.modified[step.source_index] | step.modified
    steps = [*prev.record["steps"], dict(step.record)]
    first = steps[0]
    record = {
        "operation": "+".join(s["operation"] for s in steps),
        "num_gaussians_before": first["num_gaussians_before"],
        "target_count": int(step.record["target_count"]) + int(prev.record["target_count"]),
        "inputs": dict(first["inputs"]),
        "removed_count": first["num_gaussians_before"] - len(step.scene),
        "added_count": 0,
        "modified_count": int(modified.sum()),
        "num_gaussians_after": len(step.scene),
        "steps": steps,
    }
    return EditResult(scene=step.scene, record=record, source_index=src, modified=modified)
