"""The seam every probe, sweep and workbench panel uses: captures (what to record) and interventions (what to edit).

Places have canonical names, the same in the model, probes, session cache, UI and report, built by `place` and
read back by `parse_place` (nowhere else):

    expert.{l}.attn     the pretrained (main) attention of expert layer l: the one the model uses in a plain
                        layer, the origin in a layer with a factor branch (its output = origin +
                        zero_conv(branch))
    expert.{l}.branch   the factor branch of layer l (guided layers; every layer with control_layers="all")
    expert.{l}.residual the expert's residual stream after layer l (attention and MLP added), suffix queries
    skill               the skill head's logits

Where a head group's factor lives is the model's `GuidanceConfig.reads(group)`: this project's variants put
every factor in the branch; the official config supervises object and skill heads in the origin
(`expert.{l}.attn`) and routes depth heads through the branch. `path="auto"` follows it head by head, so "the
object heads" of a capture, an overlay, a clamp and the loss are the same heads at the same place.

A place records, for the captured heads:
    pattern        attention probabilities of the suffix queries over the joint keys   [B, n, Q, S]
    depth_pattern  depth heads' probabilities over the depth tokens                    [B, n, Q, Td]
    head_out       per-head attention outputs before o_proj                             [B, n, Q, H]
Q = the suffix queries (pi0: row 0 is the state token, rows 1.. the actions; pi0.5: the actions); S = prefix tokens +
Q joint keys, addressed by name through `KeyLayout` (camera v patch p, language token i, state, action j),
never by magic offsets. `Record.stack` gives the documented `[layer, batch, head, query, key]` view.

Heads that are neither captured nor intervened on stay on the fused SDPA path; a captured head's probabilities
are computed beside it, so a capture never changes the model's output.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from typing import Literal

import torch

HeadSel = str | Sequence[int]
LayerKind = Literal["attn", "branch"]
# "auto": in a guided layer each head where its factor lives (GuidanceConfig.head_reads), elsewhere the main attention
Path = Literal["auto", "attn", "branch"]
LAYER_KINDS: tuple[LayerKind, ...] = ("attn", "branch")
SKILL = "skill"  # the skill head's place: one per model, not per layer
RESIDUAL = "residual"  # the residual stream after an expert layer: a place of its own, not a head's


# --- place names -----------------------------------------------------------------------------------------------


def place(layer: int, kind: LayerKind) -> str:
    """The canonical name of an expert layer's place: place(3, "branch") == "expert.3.branch"."""
    if kind not in LAYER_KINDS:
        raise ValueError(f"unknown place kind {kind!r}; expected one of {LAYER_KINDS}")
    return f"expert.{int(layer)}.{kind}"


def parse_place(name: str) -> tuple[int | None, str]:
    """(layer, kind) of a place name: "expert.3.branch" -> (3, "branch"), "skill" -> (None, "skill")."""
    if name == SKILL:
        return None, SKILL
    parts = name.split(".")
    kinds = (*LAYER_KINDS, RESIDUAL)
    if len(parts) == 3 and parts[0] == "expert" and parts[1].isdigit() and parts[2] in kinds:
        return int(parts[1]), parts[2]
    raise ValueError(
        f"{name!r} is not a place name (expert.<layer>.attn, expert.<layer>.branch, expert.<layer>.residual "
        f"or {SKILL})"
    )


def residual_place(layer: int) -> str:
    """The name of the residual stream after expert layer `layer`: "expert.3.residual"."""
    return f"expert.{int(layer)}.{RESIDUAL}"


@dataclasses.dataclass(frozen=True)
class Capture:
    """What to record.

    layers: expert layers (None: the guided layers of a GuidedVLA model, every layer of a plain pi0).
    heads: a head group ("object", "skill", "depth", "free", "all") or explicit indices.
    path: "auto" = in guided layers each head where its factor lives (`GuidanceConfig.head_reads`), the main
      attention elsewhere; or "attn" / "branch" for every selected head.
    patterns / head_outputs / depth_patterns / skill: which records to keep.
    residual: also record the residual stream after each selected layer, `expert.{l}.residual` field
      "residual" [B, Q, D] (suffix queries; the heads selection does not apply).
    steps: for sample_actions, which denoising steps to record ("first" = t=1, "all", or indices).
    """

    layers: Sequence[int] | None = None
    heads: HeadSel = "all"
    path: Path = "auto"
    patterns: bool = True
    head_outputs: bool = False
    depth_patterns: bool = True
    skill: bool = True
    residual: bool = False
    steps: str | Sequence[int] = "first"

    def wants_step(self, k: int) -> bool:
        if self.steps == "first":
            return k == 0
        if self.steps == "all":
            return True
        return k in tuple(self.steps)


# --- interventions ---------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class ScaleHeads:
    """Multiply the per-head outputs (before o_proj) of a head group by `scale` (0 zeroes the heads). With path
    "auto" each head is scaled where its factor lives: on an official model "all" scales origin heads 0-3, 6, 7
    and branch heads 4, 5 of the guided layers (a project model: the whole branch)."""

    heads: HeadSel
    scale: float = 0.0
    layers: Sequence[int] | None = None
    path: Path = "auto"


@dataclasses.dataclass(frozen=True)
class SetHeads:
    """Replace the per-head outputs (before o_proj) of a head group by `values` (mean ablation: a head's mean
    output over reference frames; zeros equal ScaleHeads(scale=0)). values: [B or 1, len(heads) or 1, Q or 1,
    H or 1], columns in the order of the resolved `heads`; where: optional bool [B, len(heads)], which samples'
    heads are replaced (None: all), so one batch can carry a different knockout per row. Path as ScaleHeads."""

    values: torch.Tensor
    heads: HeadSel
    layers: Sequence[int] | None = None
    path: Path = "auto"
    where: torch.Tensor | None = None

    def __post_init__(self):
        if self.values.dim() != 4 or (self.where is not None and self.where.dim() != 2):
            raise ValueError("SetHeads values must be [B, n, Q, H] (broadcastable) and where [B, n]")


@dataclasses.dataclass(frozen=True)
class ClampObjectMass:
    """Rescale the action queries' attention of the chosen heads so that the mass inside the object mask is
    exactly `alpha` (inside and outside are each rescaled proportionally, so rows still sum to 1).

    object_maps: [B, V, P] patch mask over the image keys (camera-major, patch raster); rows with an empty
    mask are left unchanged."""

    alpha: float
    object_maps: torch.Tensor
    heads: HeadSel = "object"
    layers: Sequence[int] | None = None
    path: Path = "auto"


@dataclasses.dataclass(frozen=True)
class MixDepth:
    """Replace the depth encoder's features f by d*f + (1-d)*eps (paper appendix, factor-quality ablation), with
    eps ~ N(mean, std^2) per feature channel. mean/std: the features' statistics, given (e.g. over a dataset,
    so that d=0 carries no trace of the input) or, if None, measured on the batch."""

    delta: float
    seed: int = 0
    mean: torch.Tensor | None = None
    std: torch.Tensor | None = None


@dataclasses.dataclass(frozen=True)
class ControlOff:
    """Switch the factor branch off: the layers that carry one (`layers`; default every one: the guided
    layers, or all expert layers with control_layers="all") output the main attention only."""

    layers: Sequence[int] | None = None


@dataclasses.dataclass(frozen=True, eq=False)
class ShiftHeads:
    """Add `shift(pooled)` [B, n, H] to every action query's per-head output (before o_proj) of a head group,
    where pooled [B, n, H] is those heads' output averaged over the action queries (as the skill classifier
    pools it; heads in ascending order): the pooled output moves by exactly the shift, each query keeps its
    deviation from it. An SAE's reconstruction (shift = recon - pooled), steering (a * W_dec[:, f]) or
    feature clamp, live at every denoising step."""

    shift: Callable[[torch.Tensor], torch.Tensor]
    heads: HeadSel
    layers: Sequence[int] | None = None
    path: Path = "auto"


@dataclasses.dataclass(frozen=True, eq=False)
class ShiftResidual:
    """Add `shift(x)` [B, A, D] to the action queries' residual stream x [B, A, D] after expert layer `layer`
    (the next layer reads the shifted stream): an SAE's reconstruction, steering or feature clamp there."""

    shift: Callable[[torch.Tensor], torch.Tensor]
    layer: int


Intervention = ScaleHeads | SetHeads | ClampObjectMass | MixDepth | ControlOff | ShiftHeads | ShiftResidual


# --- records ---------------------------------------------------------------------------------------------------


@dataclasses.dataclass
class KeyLayout:
    """Names of the joint key axis [prefix | suffix] = [cam0 patches, ..., language, state, actions] (pi0.5: no
    state token, the suffix is the actions alone)."""

    num_cameras: int
    tokens_per_view: int
    num_language: int
    action_horizon: int
    state_token: bool = True

    @property
    def prefix_len(self) -> int:
        return self.num_cameras * self.tokens_per_view + self.num_language

    @property
    def suffix_len(self) -> int:
        return int(self.state_token) + self.action_horizon

    @property
    def num_keys(self) -> int:
        return self.prefix_len + self.suffix_len

    def camera(self, v: int) -> slice:
        if not 0 <= v < self.num_cameras:
            raise IndexError(f"camera {v} out of range 0..{self.num_cameras - 1}")
        return slice(v * self.tokens_per_view, (v + 1) * self.tokens_per_view)

    @property
    def images(self) -> slice:
        return slice(0, self.num_cameras * self.tokens_per_view)

    @property
    def language(self) -> slice:
        start = self.num_cameras * self.tokens_per_view
        return slice(start, start + self.num_language)

    @property
    def state(self) -> int:
        if not self.state_token:
            raise KeyError("this model has no state token (pi0.5 reads the state as text in the prompt)")
        return self.prefix_len

    @property
    def actions(self) -> slice:
        start = self.prefix_len + int(self.state_token)
        return slice(start, start + self.action_horizon)

    @property
    def action_rows(self) -> slice:
        """The action queries' rows among the suffix queries (after the state row in pi0)."""
        return slice(self.actions.start - self.prefix_len, self.actions.stop - self.prefix_len)

    def name(self, j: int) -> str:
        if j < self.num_cameras * self.tokens_per_view:
            return f"cam{j // self.tokens_per_view}/patch{j % self.tokens_per_view}"
        if j < self.prefix_len:
            return f"lang{j - self.num_cameras * self.tokens_per_view}"
        if self.state_token and j == self.prefix_len:
            return "state"
        if j < self.num_keys:
            return f"action{j - self.actions.start}"
        raise IndexError(f"key {j} out of range 0..{self.num_keys - 1}")

    def index(self, name: str) -> int:
        if name == "state":
            return self.state
        if name.startswith("cam"):
            cam, patch = name[3:].split("/patch")
            return self.camera(int(cam)).start + int(patch)
        if name.startswith("lang"):
            return self.language.start + int(name[4:])
        if name.startswith("action"):
            return self.actions.start + int(name[6:])
        raise KeyError(f"unknown key name {name!r}")


@dataclasses.dataclass
class Record:
    """What one forward (or one denoising step) recorded: place name -> field -> tensor, plus the head indices
    each place holds and the key layout."""

    layout: KeyLayout
    places: dict[str, dict[str, torch.Tensor]] = dataclasses.field(default_factory=dict)
    heads: dict[str, tuple[int, ...]] = dataclasses.field(default_factory=dict)
    time: float | None = None

    def put(self, place: str, field: str, value: torch.Tensor, heads: Sequence[int] | None = None) -> None:
        # records are float32 whatever the model computes in (bfloat16 serving, guidedvla.devices)
        self.places.setdefault(place, {})[field] = value.float()
        if heads is not None:
            self.heads[f"{place}.{field}"] = tuple(heads)

    def to(self, device: torch.device | str) -> Record:
        """This record with every tensor on `device` (the model records on its own)."""
        places = {p: {f: v.to(device) for f, v in fields.items()} for p, fields in self.places.items()}
        return dataclasses.replace(self, places=places)

    def get(self, place: str, field: str) -> torch.Tensor:
        try:
            return self.places[place][field]
        except KeyError:
            raise KeyError(f"nothing recorded at {place}.{field}; recorded: {self.names()}") from None

    def names(self) -> list[str]:
        return [f"{p}.{f}" for p, fs in self.places.items() for f in fs]

    def layers(self, field: str = "pattern", path: Path = "auto") -> list[int]:
        found = set()
        for name, fields in self.places.items():
            layer, kind = parse_place(name)
            if layer is not None and field in fields and path in ("auto", kind):
                found.add(layer)
        return sorted(found)

    def at_layer(self, layer: int, field: str, path: Path = "auto") -> tuple[torch.Tensor, tuple[int, ...]]:
        """One layer's `field` [B, n, ...] and its head indices, in head order. "auto" joins the heads of both
        places of the layer (each head is recorded where its factor lives); "attn" / "branch" reads one."""
        kinds: tuple[LayerKind, ...] = LAYER_KINDS if path == "auto" else (path,)
        parts = [
            (self.heads[f"{place(layer, k)}.{field}"], self.places[place(layer, k)][field])
            for k in kinds
            if field in self.places.get(place(layer, k), {})
        ]
        if not parts:
            raise KeyError(
                f"nothing recorded for {field} at expert layer {layer} (path {path}); have {self.names()}"
            )
        heads = tuple(h for hs, _ in parts for h in hs)
        if len(set(heads)) != len(heads):
            raise ValueError(f"{field} of expert layer {layer} was recorded at both places for heads {heads}")
        order = sorted(range(len(heads)), key=heads.__getitem__)
        joined = torch.cat([t for _, t in parts], 1)
        return joined[:, order], tuple(heads[i] for i in order)

    def stack(
        self, field: str = "pattern", path: Path = "auto"
    ) -> tuple[torch.Tensor, list[int], tuple[int, ...]]:
        """[layer, batch, head, query, key] over the recorded layers, with the layer and head indices."""
        layers = self.layers(field, path)
        if not layers:
            raise KeyError(f"no {field} recorded; recorded: {self.names()}")
        per_layer = [self.at_layer(layer, field, path) for layer in layers]
        heads = {h for _, h in per_layer}
        if len(heads) != 1:
            raise ValueError(f"{field} was recorded with different heads per layer: {heads}")
        return torch.stack([t for t, _ in per_layer]), layers, heads.pop()


@dataclasses.dataclass
class Trace:
    """Records of a sample_actions call, one per captured denoising step (in step order)."""

    steps: list[Record]

    @property
    def first(self) -> Record:
        return self.steps[0]
