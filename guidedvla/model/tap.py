"""Runtime side of captures and interventions: which heads of which place need eager probabilities, how they are
edited, and where records go. Built once per forward pass; a place with nothing to do gets no Site, so it runs
exactly the fused path of an uninstrumented model."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import torch

from guidedvla.capture import (
    Capture,
    ClampObjectMass,
    ControlOff,
    HeadSel,
    Intervention,
    KeyLayout,
    LayerKind,
    MixDepth,
    Path,
    Record,
    ScaleHeads,
    SetHeads,
    ShiftHeads,
    ShiftResidual,
    place,
    residual_place,
)
from guidedvla.config import GuidanceConfig
from guidedvla.model.gemma import MASK_VALUE


def resolve_heads(sel: HeadSel, guidance: GuidanceConfig, num_heads: int) -> tuple[int, ...]:
    if isinstance(sel, str):
        if sel == "all":
            return tuple(range(num_heads))
        return guidance.heads(sel, num_heads)
    heads = tuple(int(h) for h in sel)
    bad = [h for h in heads if not 0 <= h < num_heads]
    if bad:
        raise ValueError(f"head indices {bad} out of range 0..{num_heads - 1}")
    return heads


def _layers_match(layers: Sequence[int] | None, layer: int, default: Sequence[int]) -> bool:
    return layer in (default if layers is None else tuple(layers))


def heads_at(
    path: Path, kind: LayerKind, guided: bool, heads: tuple[int, ...], reads: tuple[LayerKind, ...]
) -> tuple[int, ...]:
    """The heads among `heads` that a selection with `path` takes from the `kind` place of a layer. "auto": in
    a guided layer each head where its factor lives (`GuidanceConfig.head_reads`, `reads`), elsewhere the
    main attention."""
    if path == "auto":
        if guided:
            return tuple(h for h in heads if reads[h] == kind)
        return heads if kind == "attn" else ()
    return heads if path == kind else ()


@dataclasses.dataclass
class Site:
    """What one place (expert layer `layer`'s main attention or factor branch) must do in this forward."""

    layer: int
    kind: LayerKind
    layout: KeyLayout
    record: Record | None
    capture_heads: tuple[int, ...] = ()
    record_patterns: bool = False
    record_depth: bool = False
    head_out_heads: tuple[int, ...] = ()
    clamps: list[tuple[tuple[int, ...], ClampObjectMass]] = dataclasses.field(default_factory=list)
    scales: list[tuple[tuple[int, ...], float]] = dataclasses.field(default_factory=list)
    shifts: list[tuple[tuple[int, ...], ShiftHeads]] = dataclasses.field(default_factory=list)
    sets: list[tuple] = dataclasses.field(default_factory=list)  # SetHeads: (heads, values, where)
    loss_heads: tuple[int, ...] = ()  # heads whose probabilities a loss needs, with gradient
    skill_heads: tuple[int, ...] = ()  # heads whose outputs feed the skill classifier
    loss_probs: torch.Tensor | None = None
    skill_feature: torch.Tensor | None = None

    @property
    def name(self) -> str:
        return place(self.layer, self.kind)

    def prob_heads(self, allowed: Sequence[int], joint: bool = True, depth: bool = False) -> tuple[int, ...]:
        """Heads (among `allowed`) whose probabilities must be computed over joint keys and/or depth keys."""
        wanted = set()
        if joint:
            wanted |= set(self.loss_heads) | (set(self.capture_heads) if self.record_patterns else set())
            for heads, _ in self.clamps:
                wanted |= set(heads)
        if depth and self.record_depth:
            wanted |= set(self.capture_heads)
        return tuple(sorted(wanted & set(allowed)))

    def edit_probs(self, probs: torch.Tensor, heads: tuple[int, ...], mask: torch.Tensor | None) -> bool:
        """Apply mass clamps in place on probs [B, n, Q, S] (rows for `heads`). Returns whether anything changed."""
        changed = False
        for clamp_heads, clamp in self.clamps:
            rows = [i for i, h in enumerate(heads) if h in clamp_heads]
            if rows:
                probs[:, rows] = clamp_mass(probs[:, rows], clamp, self.layout, mask)
                changed = True
        return changed

    def put_pattern(self, probs: torch.Tensor, heads: tuple[int, ...], field: str = "pattern") -> None:
        """Hand probabilities [B, n, Q, S] of `heads` to the losses and the record."""
        if self.loss_heads and field == "pattern":
            rows = [heads.index(h) for h in self.loss_heads if h in heads]
            if rows:
                self.loss_probs = probs[:, rows]
        wanted = self.record_patterns if field == "pattern" else self.record_depth
        if self.record is None or not wanted:
            return
        rows = [i for i, h in enumerate(heads) if h in self.capture_heads]
        if rows:
            self.record.put(self.name, field, probs[:, rows].detach(), [heads[r] for r in rows])

    def finish_heads(self, heads_out: torch.Tensor) -> torch.Tensor:
        """Head-output interventions and records on [B, N, Q, H] (suffix queries)."""
        for heads, scale in self.scales:
            factor = heads_out.new_ones(heads_out.shape[1])
            factor[list(heads)] = scale
            heads_out = heads_out * factor[None, :, None, None]
        for heads, values, where in self.sets:
            old = heads_out[:, list(heads)]
            new = values.to(old).expand_as(old)
            if where is not None:
                new = torch.where(where.to(old.device)[:, :, None, None], new, old)
            heads_out = heads_out.index_copy(1, torch.tensor(heads, device=old.device), new)
        for heads, shift in self.shifts:
            rows, cols = self.layout.action_rows, list(heads)
            delta = shift.shift(heads_out[:, cols, rows].mean(2)).to(heads_out.dtype)  # [B, n, H]
            full = torch.zeros_like(heads_out)
            full[:, cols, rows] = delta[:, :, None]
            heads_out = heads_out + full
        if self.skill_heads:
            rows = self.layout.action_rows
            self.skill_feature = heads_out[:, list(self.skill_heads), rows].mean(dim=(1, 2))  # [B, H]
        if self.record is not None and self.head_out_heads:
            self.record.put(
                self.name, "head_out", heads_out[:, list(self.head_out_heads)].detach(), self.head_out_heads
            )
        return heads_out


def set_columns(edit: SetHeads, here: tuple[int, ...], heads: tuple[int, ...]):
    """(here, values, where) of a SetHeads at a place that holds the heads `here` among its resolved `heads`."""
    cols = [heads.index(h) for h in here]
    values = edit.values if edit.values.shape[1] == 1 else edit.values[:, cols]
    return here, values, None if edit.where is None else edit.where[:, cols]


def clamp_mass(probs: torch.Tensor, clamp: ClampObjectMass, layout: KeyLayout, mask: torch.Tensor | None):
    """probs [B, n, Q, S]: set the action rows' mass inside the object mask to alpha, keeping each row's shape
    inside and outside the mask. A row with (almost) no mass on one side spreads that side's share uniformly
    over its attendable keys. Rows of samples with an empty mask are left as they are."""
    B, n, Q, S = probs.shape
    maps = clamp.object_maps.to(probs).reshape(B, -1)  # the intervention's maps may be on the CPU
    inside = probs.new_zeros(B, S)
    inside[:, : maps.shape[1]] = (maps > 0).to(probs.dtype)
    inside = inside[:, None, None, :]  # [B, 1, 1, S]
    attendable = (
        torch.ones_like(probs) if mask is None else (mask > MASK_VALUE / 2).to(probs.dtype).expand_as(probs)
    )
    m = (probs * inside).sum(-1, keepdim=True)
    alpha = float(clamp.alpha)
    in_keys, out_keys = attendable * inside, attendable * (1 - inside)
    uniform_in = in_keys / in_keys.sum(-1, keepdim=True).clamp_min(1)
    uniform_out = out_keys / out_keys.sum(-1, keepdim=True).clamp_min(1)
    eps = 1e-12
    new_in = torch.where(m > eps, probs * inside * (alpha / m.clamp_min(eps)), alpha * uniform_in)
    new_out = torch.where(
        (1 - m) > eps,
        probs * (1 - inside) * ((1 - alpha) / (1 - m).clamp_min(eps)),
        (1 - alpha) * uniform_out,
    )
    clamped = new_in + new_out
    rows = torch.zeros(1, 1, Q, 1, dtype=torch.bool, device=probs.device)
    rows[:, :, layout.action_rows] = True
    has_mask = (maps.sum(-1) > 0)[:, None, None, None]
    return torch.where(rows & has_mask, clamped, probs)


class Tap:
    """Per-forward plan built from a Capture, a list of interventions and the losses' needs."""

    def __init__(
        self,
        layout: KeyLayout,
        guidance: GuidanceConfig,
        guided_layers: tuple[int, ...],
        num_layers: int,
        num_heads: int,
        capture: Capture | None = None,
        intervene: Sequence[Intervention] = (),
        loss_object_heads: tuple[int, ...] = (),
        loss_skill_heads: tuple[int, ...] = (),
        control_layers: tuple[int, ...] | None = None,
    ):
        self.layout, self.guidance, self.guided_layers = layout, guidance, guided_layers
        self.num_heads = num_heads
        self.reads = guidance.head_reads(num_heads)
        self.capture = capture
        self.record = Record(layout) if self.capture is not None else None
        self.interventions = list(intervene)
        self.sites: dict[str, Site] = {}
        default_layers = guided_layers if guided_layers else tuple(range(num_layers))
        self._default_layers = default_layers
        branches = guided_layers if control_layers is None else control_layers
        self.control_off = {
            layer
            for i in self.interventions
            if isinstance(i, ControlOff)
            for layer in (branches if i.layers is None else i.layers)
        }
        self._loss_object_heads, self._loss_skill_heads = loss_object_heads, loss_skill_heads
        # an uninstrumented forward: no Site anywhere, every place runs the plain fused path
        self._plain = (
            capture is None and not self.interventions and not (loss_object_heads or loss_skill_heads)
        )
        for i in self.interventions:
            if not isinstance(
                i,
                ScaleHeads | SetHeads | ClampObjectMass | MixDepth | ControlOff | ShiftHeads | ShiftResidual,
            ):
                raise TypeError(f"unknown intervention {i!r}")

    def finish_residual(self, layer: int, x: torch.Tensor) -> torch.Tensor:
        """The residual stream x [B, Q, D] after expert layer `layer`, shifted (ShiftResidual) and recorded."""
        for i in self.interventions:
            if isinstance(i, ShiftResidual) and i.layer == layer:
                rows = self.layout.action_rows
                full = torch.zeros_like(x)
                full[:, rows] = i.shift(x[:, rows]).to(x.dtype)
                x = x + full
        c = self.capture
        if self.record is not None and c.residual and _layers_match(c.layers, layer, self._default_layers):
            self.record.put(residual_place(layer), "residual", x.detach())
        return x

    def _heads_at(self, path: Path, kind: LayerKind, guided: bool, sel: HeadSel) -> tuple[int, ...]:
        return heads_at(path, kind, guided, resolve_heads(sel, self.guidance, self.num_heads), self.reads)

    def site(self, layer: int, kind: LayerKind) -> Site | None:
        """The Site of expert layer `layer`'s `kind` place, or None when it has nothing to do."""
        if self._plain:
            return None
        guided = layer in self.guided_layers
        s = Site(layer=layer, kind=kind, layout=self.layout, record=self.record)
        c = self.capture
        if c is not None and _layers_match(c.layers, layer, self._default_layers):
            heads = self._heads_at(c.path, kind, guided, c.heads)
            if heads:
                s.capture_heads = heads
                s.record_patterns, s.record_depth = c.patterns, c.depth_patterns
                s.head_out_heads = heads if c.head_outputs else ()
        for i in self.interventions:
            if not isinstance(i, ScaleHeads | SetHeads | ClampObjectMass | ShiftHeads) or not _layers_match(
                i.layers, layer, self._default_layers
            ):
                continue
            heads = self._heads_at(i.path, kind, guided, i.heads)
            if not heads:
                continue
            if isinstance(i, ScaleHeads):
                s.scales.append((heads, float(i.scale)))
            elif isinstance(i, ShiftHeads):
                s.shifts.append((heads, i))
            elif isinstance(i, SetHeads):
                s.sets.append(set_columns(i, heads, resolve_heads(i.heads, self.guidance, self.num_heads)))
            else:
                s.clamps.append((heads, i))
        if guided:
            # the losses read the heads where the config puts their factor (official: the origin)
            s.loss_heads = heads_at("auto", kind, True, self._loss_object_heads, self.reads)
            s.skill_heads = heads_at("auto", kind, True, self._loss_skill_heads, self.reads)
        active = (s.record_patterns or s.record_depth) and s.capture_heads
        edits = s.clamps or s.scales or s.sets or s.shifts
        if not (active or s.head_out_heads or edits or s.loss_heads or s.skill_heads):
            return None
        self.sites[s.name] = s
        return s
