"""Object grounding: the mass of the action queries' attention inside the object mask (the paper's m) and the
argmax-hit accuracy (the image key an action query attends most lies inside the mask), per head, per layer and
per head group.

m uses the loss's own definition (`guidedvla.losses.object_key_mask`: labelled patches of valid views weigh 1,
every other key 0; m is the raw attention probability on them, not renormalised over the image) and its validity
rule: a frame with no valid view (every mask empty or unlabelled) does not count. Chance level is reported
beside: `mask_fraction` is the m of attention spread uniformly over the image keys.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from guidedvla.config import GuidanceConfig
from guidedvla.errors import UserError
from guidedvla.losses import object_key_mask
from probes.extract import StepRecord

GROUPS = ("object", "skill", "depth", "free")


def head_groups(guidance: GuidanceConfig, num_heads: int) -> list[str]:
    """The group of each head index under the head partition of `guidance` (for "pi0" and "mixture", the
    partition a GuidedVLA model with the same fields would use, so models are compared head for head)."""
    groups = ["free"] * num_heads
    for name in ("object", "skill", "depth"):
        for h in getattr(guidance, f"{name}_heads"):
            if h < num_heads:
                groups[h] = name
    return groups


def probe_layers(guidance: GuidanceConfig, depth: int) -> tuple[int, ...]:
    """The layers a head-group summary is taken over: the guided layers, or for a plain pi0 the layers a
    GuidedVLA model of its size would guide (the third quartile)."""
    return GuidanceConfig(variant="all", guided_layers=guidance.guided_layers).layers(depth)


def object_key_masks(record: StepRecord, frames: slice = slice(None)) -> np.ndarray:
    """[T, V*P] the loss's key weights per frame (`guidedvla.losses.object_key_mask`): 1 on the labelled patches
    of valid views, 0 elsewhere."""
    T, V, P = record.object_maps[frames].shape
    maps = torch.from_numpy(record.object_maps[frames].astype(np.float32))
    return object_key_mask(maps, torch.from_numpy(record.object_valid[frames]), V * P).numpy()


def object_mass_by_view(record: StepRecord, frames: slice = slice(None)) -> np.ndarray:
    """[T, L, N, V]: the part of the paper's m that lies on camera v (attention inside v's mask, not
    renormalised), so that m = the sum over v. A view without a valid mask contributes 0."""
    attn = record.attn[frames].astype(np.float32)
    T, L, N, V, P = attn.shape
    keys = object_key_masks(record, frames).reshape(T, V, P)
    return np.einsum("tlnvp,tvp->tlnv", attn, keys)


def frame_masses(record: StepRecord) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per frame: the paper's object mass m [T, L, N] (the one definition every panel, report and sweep shows),
    the argmax-hit accuracy [T, L, N] (averaged over action queries, and over the steps the record read) and the
    validity [T] of the frame (the loss's rule)."""
    key_mask = object_key_masks(record)  # [T, V*P]
    mass = object_mass_by_view(record).sum(-1)
    argmax = record.argmax.astype(np.int64)  # [T, S, L, N, A]
    hits = np.take_along_axis(key_mask[:, None, None, None, :], argmax, axis=-1).mean((1, -1))
    return mass, hits, key_mask.sum(-1) > 0


def _require_masks(records: Sequence[StepRecord]) -> None:
    if not records:
        raise UserError("no episodes were extracted; pass a dataset with at least one episode")
    if not any(r.object_valid.any() for r in records):
        raise UserError(
            "the dataset has no labelled object mask on any frame, so object grounding cannot be measured; "
            "collect it with object masks"
        )


def attention_measures(
    records: Sequence[StepRecord], guidance: GuidanceConfig, types: Sequence[str], cameras: Sequence[str]
) -> dict:
    """What the heads do, measured without labels over every frame of `records`: the entropy (nats) of the
    action queries' attention over the joint keys (lower: more focused), its mass on each token type (`types`,
    `probes.extract.token_types`) and on each camera slot (`cameras`; None for a slot no frame fills).

    Returns {"frames", "per_head": rows (layer, head, group, place, entropy, mass_<type>..., mass_camera:
    {camera: mass}) ranked by entropy, lowest first, "per_group": the same over `probe_layers` per group}."""
    if not records:
        raise UserError("no episodes were extracted; pass a dataset with at least one episode")
    entropy = np.concatenate([r.entropy for r in records])  # [F, L, N]
    key_mass = np.concatenate([r.key_mass for r in records])  # [F, L, N, Y]
    present = np.concatenate([r.image_masks for r in records])  # [F, V]
    camera = np.concatenate([r.attn.astype(np.float32).sum(-1) for r in records])  # [F, L, N, V]
    first = records[0]
    heads_ok, N = first.attn_heads, first.attn_heads.shape[1]
    groups = head_groups(guidance, N)

    def row(sel_layers, heads) -> dict:
        pick = np.ix_(np.arange(len(entropy)), sel_layers, heads)
        cams = {  # over the frames the camera fills
            name: float(camera[fills][:, sel_layers][:, :, heads, v].mean()) if fills.any() else None
            for v, (name, fills) in enumerate(zip(cameras, present.T, strict=True))
        }
        return {
            "entropy": float(entropy[pick].mean()),
            **{f"mass_{t}": float(key_mass[pick][..., y].mean()) for y, t in enumerate(types)},
            "mass_camera": cams,
        }

    per_head = [
        {"layer": int(layer), "head": h, "group": groups[h], "place": first.places[i][h]} | row([i], [h])
        for i, layer in enumerate(first.layers)
        for h in range(N)
        if heads_ok[i, h]
    ]
    per_head.sort(key=lambda r: r["entropy"])
    layers = probe_layers(guidance, first.num_layers)
    rows = first.rows(layers)
    per_group = []
    for name in GROUPS:
        hs = [h for h in range(N) if groups[h] == name and heads_ok[rows, h].all()]
        if hs:
            per_group.append({"group": name, "layers": list(layers), "heads": hs} | row(rows, hs))
    return {
        "frames": int(len(entropy)),
        "per_head": per_head,
        "per_group": per_group,
    }


def grounding(records: Sequence[StepRecord], guidance: GuidanceConfig) -> dict:
    """Mass inside the mask and argmax-hit accuracy over the valid frames of `records`.

    Returns {"frames", "mask_fraction", "per_head": rows ranked by mass (layer, head, group, place: where the
    head was read, mass, hit), "per_layer": rows (layer, places: the places its heads were read from, mass,
    hit over the heads that attend the image), "per_group": rows (group,
    layers, heads, mass, hit over `probe_layers`), "object": the object-head row of per_group}."""
    _require_masks(records)
    masses, hits, key_fracs = [], [], []
    for r in records:
        m, h, valid = frame_masses(r)
        masses.append(m[valid])
        hits.append(h[valid])
        P = r.attn.shape[-1]
        keys = object_key_masks(r)
        attendable = r.image_masks.sum(-1) * P  # uniform attention over the present cameras' patches
        key_fracs.append(keys.sum(-1)[valid] / np.maximum(attendable[valid], 1))
    mass, hit = np.concatenate(masses), np.concatenate(hits)  # [F, L, N]
    first = records[0]
    heads_ok = first.attn_heads  # [L, N]
    N = heads_ok.shape[1]
    groups = head_groups(guidance, N)
    per_head = [
        {
            "layer": int(layer),
            "head": h,
            "group": groups[h],
            "place": first.places[i][h],
            "mass": float(mass[:, i, h].mean()),
            "hit": float(hit[:, i, h].mean()),
        }
        for i, layer in enumerate(first.layers)
        for h in range(N)
        if heads_ok[i, h]
    ]
    per_head.sort(key=lambda row: -row["mass"])
    per_layer = []
    for i, layer in enumerate(first.layers):
        hs = np.flatnonzero(heads_ok[i])
        per_layer.append(
            {
                "layer": int(layer),
                "places": sorted(set(first.places[i])),
                "mass": float(mass[:, i, hs].mean()),
                "hit": float(hit[:, i, hs].mean()),
            }
        )
    layers = probe_layers(guidance, first.num_layers)
    rows = first.rows(layers)
    per_group = []
    for name in GROUPS:
        hs = [h for h in range(N) if groups[h] == name and heads_ok[rows, h].all()]
        if not hs:
            continue
        per_group.append(
            {
                "group": name,
                "layers": list(layers),
                "heads": hs,
                "mass": float(mass[:, rows][:, :, hs].mean()),
                "hit": float(hit[:, rows][:, :, hs].mean()),
            }
        )
    return {
        "frames": int(mass.shape[0]),
        "mask_fraction": float(np.concatenate(key_fracs).mean()),
        "per_head": per_head,
        "per_layer": per_layer,
        "per_group": per_group,
        "object": next((g for g in per_group if g["group"] == "object"), None),
    }
