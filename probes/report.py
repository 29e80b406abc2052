"""Scripted probe report: `guidedvla-probe report --ckpt A [--compare B] --data DIR --out DIR`.

Writes into OUT: `results.json` (keys in the README's "Probe reports" section), one PNG per figure, and
`report.html`, which embeds the PNGs (base64) and needs nothing else to open. Extractions are cached in a
session (OUT/session unless given), so a second report over the same checkpoints and dataset only redraws, and
the workbench opened on that session reads the same records; sweep curves are drawn for every sweep the session
holds.

Beyond attention maps (issue 19, `Sections`), per model on the report's own extracted episodes: the causal head
scan (`probes.headscan`, OUT/headscan_<label>/), attribution of the keyframe episode's chunk with the
model-randomisation check (`probes.attribution`, OUT/attribution_<label>/) and a TopK SAE on a place of the
action path (`probes.sae`, from the records the report extracted; OUT/sae_<label>/).
"""

from __future__ import annotations

import base64
import dataclasses
import html
import json
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from guidedvla.capture import parse_place
from guidedvla.data.open import Dataset, open_dataset
from guidedvla.demo import resolve
from guidedvla.errors import UserError
from guidedvla.model import Pi0Model
from guidedvla.processor import camera_name
from probes import attribution, headscan, sae
from probes.attribution import DEFAULT_IG_STEPS
from probes.embed import DEFAULT_TSNE, decoupling
from probes.extract import (
    SKILL_KEY,
    ExtractSpec,
    StepRecord,
    extract,
    frames_processor,
    load_model,
    missing_labels,
    open_frames,
    skill_names,
    token_types,
)
from probes.grounding import GROUPS, attention_measures, grounding, head_groups, probe_layers
from probes.skill import fit_linear_probe, skill_features, skill_head, skill_probes
from probes.sweep import slope_test, sweep_rows
from sessions import Session, atomic_path, atomic_write_json, atomic_write_text

RESULTS_SCHEMA = "guidedvla-probe-report/1"
GROUP_COLOURS = {"object": "#e6b400", "skill": "#2ca02c", "depth": "#1f77b4", "free": "#9a9a9a"}
KEYFRAMES = 7  # paper appendix: 7 stages of an episode per figure
HEADSCAN_STRIDE = 8  # the demo's 617 frames -> 80 scanned
SAE_DEFAULTS = {"width": 64, "k": 4, "steps": 400}  # small: the demo's SAE trains in seconds
TOP_HEADS, TOP_FEATURES, TOP_TOKENS = 10, 5, 5

COMPLETENESS_LIMIT = 0.01  # an IG completeness error the page calls out


@dataclasses.dataclass(frozen=True)
class Sections:
    """The issue-19 sections of each model and their settings; None leaves a section out. `headscan`: the
    knockout mode, with `headscan_top_k` heads rolled out on `headscan_scenes` scenes per task (both or neither);
    `attribution`: the method, on `attribution_frames` of the keyframe episode (None: its middle frame), through
    the Euler loop or one step (`attribution_mode`), `attribution_ig_steps` integrated-gradients nodes;
    `sae_place`: where the SAE reads. Build one from command-line flags with `sections(...)`."""

    headscan: str | None = "zero"
    headscan_stride: int = HEADSCAN_STRIDE
    headscan_top_k: int | None = None
    headscan_scenes: int | None = None
    attribution: str | None = "ig"
    attribution_frames: tuple[int, ...] | None = None
    attribution_mode: str = "step"  # complete to ~0.1% at 32 nodes; "sample" needed ~128 on the demo
    attribution_ig_steps: int = DEFAULT_IG_STEPS
    sae_place: str | None = "skill"
    sae_width: int = SAE_DEFAULTS["width"]
    sae_k: int = SAE_DEFAULTS["k"]
    sae_steps: int = SAE_DEFAULTS["steps"]

    def __post_init__(self):
        if self.headscan is not None and self.headscan not in headscan.MODES:
            raise UserError(f"--headscan {self.headscan!r} must be one of {', '.join(headscan.MODES)} or off")
        if (self.headscan_top_k is None) != (self.headscan_scenes is None):
            raise UserError("--headscan-top-k and --headscan-scenes go together: pass both, or neither")
        if self.attribution is not None and self.attribution not in attribution.METHODS:
            raise UserError(
                f"--attribution {self.attribution!r} must be one of {', '.join(attribution.METHODS)} or off"
            )
        if self.attribution_mode not in attribution.MODES:
            raise UserError(
                f"--attribution-mode {self.attribution_mode!r} must be one of {', '.join(attribution.MODES)}"
            )
        if self.sae_place is not None:
            sae.place_syntax(self.sae_place)
            if not 1 <= self.sae_k <= self.sae_width:
                raise UserError(f"--sae-k {self.sae_k} must lie in 1..--sae-width ({self.sae_width})")


def sections(
    headscan: str = "zero",
    headscan_stride: int | None = None,
    headscan_top_k: int | None = None,
    headscan_scenes: int | None = None,
    attribution: str = "ig",
    attribution_frames: str | None = None,
    attribution_mode: str | None = None,
    attribution_ig_steps: int | None = None,
    sae_place: str = "skill",
    sae_width: int | None = None,
    sae_k: int | None = None,
    sae_steps: int | None = None,
) -> Sections:
    """`Sections` from the report's flags ("off" leaves a section out; None: a flag not given): a flag that
    configures a section left out is refused, so nothing the user asked for is silently dropped."""
    for section, value, flags in (
        ("--headscan", headscan, {"--headscan-stride": headscan_stride, "--headscan-top-k": headscan_top_k,
                                  "--headscan-scenes": headscan_scenes}),
        ("--attribution", attribution, {"--attribution-frames": attribution_frames,
                                        "--attribution-mode": attribution_mode,
                                        "--attribution-ig-steps": attribution_ig_steps}),
        ("--sae-place", sae_place, {"--sae-width": sae_width, "--sae-k": sae_k, "--sae-steps": sae_steps}),
    ):  # fmt: skip
        given = [flag for flag, v in flags.items() if v is not None]
        if value == "off" and given:
            raise UserError(
                f"{given[0]} configures the section that {section} off leaves out; drop one of them"
            )
    frames = None
    if attribution_frames is not None:
        try:
            frames = tuple(int(t) for t in attribution_frames.split(",") if t)
        except ValueError:
            frames = ()
        if not frames or min(frames) < 0:
            raise UserError(f"--attribution-frames {attribution_frames!r} must be frame indices like 10,40")
    tuned = {
        "headscan_stride": headscan_stride, "headscan_top_k": headscan_top_k, "headscan_scenes": headscan_scenes,
        "attribution_mode": attribution_mode, "attribution_ig_steps": attribution_ig_steps, "sae_width": sae_width,
        "sae_k": sae_k, "sae_steps": sae_steps,
    }  # fmt: skip
    return Sections(
        headscan=None if headscan == "off" else headscan,
        attribution=None if attribution == "off" else attribution,
        attribution_frames=frames,
        sae_place=None if sae_place == "off" else sae_place,
        **{k: v for k, v in tuned.items() if v is not None},  # the rest: Sections' defaults
    )


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, out: Path, name: str) -> str:
    path = out / f"{name}.png"
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=90, bbox_inches="tight")
    _plt().close(fig)
    return path.name


# --- figures ---------------------------------------------------------------------------------------------------


# the per-head heatmaps: (row key, title, colour range) with object masks, and the label-free ones without
MASK_PANELS = (("mass", "mass inside mask m", (0, 1)), ("hit", "argmax-hit", (0, 1)))
LABEL_FREE_PANELS = (
    ("entropy", "attention entropy (nats)", (None, None)),
    ("mass_image", "mass on images", (0, 1)),
)


def head_heatmaps(
    records: Sequence[StepRecord], table: dict, label: str, out: Path, panels=MASK_PANELS
) -> str:
    """Layer x head heatmaps of two per-head measures of `table["per_head"]` (`panels`; by default the mass
    inside the mask and the argmax-hit accuracy)."""
    plt = _plt()
    L, N = records[0].attn_heads.shape
    grids = {k: np.full((L, N), np.nan) for k, _, _ in panels}
    for row in table["per_head"]:
        i = records[0].layers.index(row["layer"])
        for k in grids:
            grids[k][i, row["head"]] = row[k]
    fig, axes = plt.subplots(1, 2, figsize=(3 + 1.3 * N, 1.5 + 0.35 * L), layout="constrained")
    for ax, (k, title, (lo, hi)) in zip(axes, panels, strict=True):
        im = ax.imshow(grids[k], vmin=lo, vmax=hi, cmap="viridis", aspect="auto")
        ax.set(title=f"{label}: {title}", xlabel="head", ylabel="layer", xticks=range(N), yticks=range(L))
        ax.set_yticklabels([layer_label(heads) for heads in records[0].places], fontsize=7)
        fig.colorbar(im, ax=ax, fraction=0.046)
    return _save(fig, out, f"{label}_heads")


def layer_label(head_places: list[str]) -> str:
    """A layer's tick label from the places its heads were read from: "9.attn", or "9.attn+branch" where the
    factors live in both (the official config: object and skill in the origin, depth in the branch)."""
    parsed = [parse_place(p) for p in head_places]
    kinds = "+".join(dict.fromkeys(kind for _, kind in parsed))
    return f"{parsed[0][0]}.{kinds}"


def embedding_figure(dec: dict, label: str, out: Path) -> str:
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(10, 4.5))
    for ax, key, title in ((axes[0], "tsne", f"t-SNE ({dec['method']})"), (axes[1], "pca", "PCA")):
        for g in GROUPS:
            sel = dec["groups"] == g
            if sel.any():
                ax.scatter(*dec[key][sel].T, s=3, alpha=0.6, c=GROUP_COLOURS[g], label=g)
        ax.set(title=f"{label}: head outputs, {title}", xticks=[], yticks=[])
    axes[0].legend(markerscale=4, fontsize=8)
    fig.suptitle(
        f"silhouette {dec['silhouette']:.2f}, kNN accuracy {dec['knn_accuracy']:.2f} "
        f"(chance {dec['knn_chance']:.2f})",
        fontsize=9,
    )
    return _save(fig, out, f"{label}_tsne")


def _upsample(grid_values: np.ndarray, size: int) -> np.ndarray:
    """[g*g] raster values -> [size, size]: pixel (y, x) shows the cell (y*g // size, x*g // size), so a patch
    grid over an image of the model's size covers exactly its patch's pixels."""
    g = int(round(np.sqrt(grid_values.size)))
    cells = np.arange(size) * g // size
    return grid_values.reshape(g, g)[np.ix_(cells, cells)]


def keyframe_grid(
    model: Pi0Model, frames, record: StepRecord, label: str, out: Path
) -> tuple[str, list[int]]:
    """Paper appendix figure: 7 stages of an episode; rows RGB, object-head attention, depth, depth-head
    attention (camera 0, mean over the object / depth heads of the guided layers)."""
    plt = _plt()
    T = record.num_frames
    picks = sorted(set(np.linspace(0, T - 1, KEYFRAMES).round().astype(int).tolist()))
    start = frames.episode_items(record.episode).start
    g = model.guidance
    N = record.attn_heads.shape[1]
    layers = probe_layers(g, record.num_layers)
    rows_idx = record.rows(layers)
    obj_heads = [h for h in g.object_heads if record.attn_heads[rows_idx, h].all()]
    depth_heads = (
        [h for h in g.depth_heads if h < N and record.depth_heads[rows_idx, h].all()]
        if record.depth_heads is not None
        else []
    )
    items = [frames[start + t] for t in picks]
    rows = ["RGB", "object-head attention"] + (
        ["depth", "depth-head attention"] if items[0]["depth_valid"] else []
    )
    fig, axes = plt.subplots(
        len(rows), len(picks), figsize=(1.6 * len(picks), 1.7 * len(rows)), squeeze=False
    )
    size = items[0]["images"].shape[-1]
    for c, (t, item) in enumerate(zip(picks, items, strict=True)):
        rgb = ((item["images"][0].permute(1, 2, 0).numpy() + 1) / 2).clip(0, 1)
        axes[0, c].imshow(rgb, interpolation="nearest")
        axes[0, c].set_title(f"t={t}", fontsize=8)
        axes[1, c].imshow(rgb, interpolation="nearest")
        if obj_heads:
            attn = record.attn[t, rows_idx][:, obj_heads, 0].astype(np.float32).mean((0, 1))
            axes[1, c].imshow(
                _upsample(attn / max(attn.max(), 1e-9), size), cmap="inferno", alpha=0.6, vmin=0, vmax=1
            )
        if len(rows) > 2:
            depth = item["depth"].numpy()
            axes[2, c].imshow(depth, cmap="magma_r")
            axes[3, c].imshow(depth, cmap="gray_r")
            if depth_heads:
                d = record.depth_attn[t, rows_idx][:, depth_heads].astype(np.float32).mean((0, 1))
                axes[3, c].imshow(
                    _upsample(d / max(d.max(), 1e-9), depth.shape[0]),
                    cmap="inferno",
                    alpha=0.6,
                    vmin=0,
                    vmax=1,
                )
    for r, name in enumerate(rows):
        axes[r, 0].set_ylabel(name, fontsize=8)
        for ax in axes[r]:
            ax.set_xticks([])
            ax.set_yticks([])
    fig.suptitle(f"{label}: episode {record.episode} ({record.task})", fontsize=9)
    return _save(fig, out, f"{label}_keyframes"), picks


def predicted_skills(records: Sequence[StepRecord], episode: int, model: Pi0Model) -> tuple[np.ndarray, str]:
    """[T, K] predicted skill distribution over the episode: the skill head's, or (a model without one) the
    paper's linear probe on f-bar trained on the other episodes."""
    rec = next(r for r in records if r.episode == episode)
    if rec.skill_logits is not None:
        return torch.softmax(torch.from_numpy(rec.skill_logits), -1).numpy(), "skill head"
    others = [r for r in records if r.episode != episode]
    if not others:
        raise UserError("the skill timeline of a model without a skill head needs at least 2 episodes")
    layers = probe_layers(model.guidance, rec.num_layers)
    heads = [
        h
        for h in range(rec.head_out.shape[2])
        if head_groups(model.guidance, rec.head_out.shape[2])[h] == "skill"
    ]
    x_train = skill_features(others, layers, heads)
    mean, std = x_train.mean(0), x_train.std(0) + 1e-6
    probe = fit_linear_probe((x_train - mean) / std, np.concatenate([r.skill_soft for r in others]))
    x = (skill_features([rec], layers, heads) - mean) / std
    return torch.softmax(probe.logits(x), -1).numpy(), "linear probe on f-bar"


def skill_timeline(
    records, episode: int, model: Pi0Model, names: list[str] | None, label: str, out: Path
) -> str:
    plt = _plt()
    """The skill labels over the episode above the predicted distribution (the skill head's alone, with a note,
    for a dataset without skill ids)."""
    rec = next(r for r in records if r.episode == episode)
    pred, source = predicted_skills(records, episode, model)
    K = pred.shape[1]
    names = names if names and len(names) == K else [f"skill {k}" for k in range(K)]
    labelled = rec.skill_soft is not None
    fig, axes = plt.subplots(1 + labelled, 1, figsize=(8, 2 + 2 * labelled), sharex=True, squeeze=False)
    axes = axes[:, 0]
    t = np.arange(rec.num_frames)
    colours = plt.get_cmap("tab10")(np.arange(K) % 10)
    title = f"{label}: skill over episode {episode}"
    if labelled:
        axes[0].stackplot(t, rec.skill_soft.T, colors=colours)
        axes[0].set(ylabel="label", ylim=(0, 1), title=title)
    else:
        axes[0].set_title(f"{title} (no skill ids in this dataset ({SKILL_KEY}): no label row)", fontsize=9)
    axes[-1].stackplot(t, pred.T, colors=colours, labels=names)
    axes[-1].set(ylabel=source, ylim=(0, 1), xlabel="frame")
    axes[-1].legend(fontsize=6, ncol=min(K, 5), loc="upper right")
    return _save(fig, out, f"{label}_skills")


def sweep_figure(name: str, rows: list[dict], out: Path) -> str:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(4.5, 3.5))
    x = [r["quality"]["value"] for r in rows]
    y = [r["success"] for r in rows]
    lo = [r["success"] - r["ci"][0] for r in rows]
    hi = [r["ci"][1] - r["success"] for r in rows]
    ax.errorbar(x, y, yerr=[lo, hi], marker="o", capsize=3)
    for r, xi, yi in zip(rows, x, y, strict=True):
        ax.annotate(f"{r['level']:g}", (xi, yi), textcoords="offset points", xytext=(4, 4), fontsize=7)
    ax.set(xlabel=f"measured {rows[0]['quality']['metric']}", ylabel="success (95% Wilson)", ylim=(0, 1))
    ax.set_title(f"sweep {name}: success vs factor quality", fontsize=9)
    return _save(fig, out, f"sweep_{name}")


# --- the report ------------------------------------------------------------------------------------------------


def _jsonable(dec: dict) -> dict:
    return {k: v for k, v in dec.items() if not isinstance(v, np.ndarray)}


# --- beyond attention maps: head scan, attribution, SAE -----------------------------------------------------------


def headscan_section(
    model: Pi0Model, frames, session: Session, episodes: list[int], spec: ExtractSpec, sections: Sections,
    label: str, out: Path,
) -> tuple[dict, str]:  # fmt: skip
    """`probes.headscan.scan` on every `headscan_stride`-th frame of the report's episodes with the extraction's
    noise (cached in the session), and with `headscan_top_k` its closed loop of the top heads and of the head
    groups (arms cached in the session too); headscan.json and the heat map in OUT/headscan_<label>/. Returns
    (the scan's result, the heat map's name)."""
    started = time.perf_counter()
    result = headscan.scan(
        model, frames, session, episodes=episodes, mode=sections.headscan, stride=sections.headscan_stride,
        seed=spec.seed, num_steps=spec.num_steps,
    )  # fmt: skip
    if sections.headscan_top_k is not None:
        result["closed_loop"] = headscan.closed_loop(
            model, frames, result, session=session, top_k=sections.headscan_top_k,
            episodes=sections.headscan_scenes, cells="both", workers=0,  # the model loaded here, no copies
        )  # fmt: skip
    folder = out / f"headscan_{label}"
    _, png = headscan.write(result, folder)
    return result | {
        "folder": folder.name,
        "seconds": time.perf_counter() - started,
    }, f"{folder.name}/{png.name}"


def randomisation_verdict(check: dict) -> tuple[bool | None, str]:
    """(passed, the sentence the page prints) for `attribution.randomisation_check`'s correlations."""
    random, control = check["random"], check["control"]
    said = (
        f"the Spearman correlation of |patch attributions| with a randomised action expert's is {random:.3f}, "
        f"against {control:.3f} for the trained model under other noise"
    )
    if not (np.isfinite(random) and np.isfinite(control)):
        passed, judged = None, "undefined (constant attributions), so it cannot be judged"
    elif random < control:
        passed, judged = True, "random < control, the attribution depends on the trained weights"
    else:
        passed = False
        judged = (
            "random >= control, the attribution does not depend on the trained weights more than on the noise "
            "(the check fails; read the maps with care)"
        )
    return passed, f"Model randomisation: {said}: {judged}."


def attribution_section(
    model: Pi0Model, frames, episode: int, spec: ExtractSpec, sections: Sections, label: str, out: Path
) -> tuple[dict, str]:
    """`probes.attribution.attribute_frames` (method `sections.attribution`, the whole chunk's sum, the
    extraction's noise, with the model-randomisation check) on `attribution_frames` of `episode` (default its
    middle frame); attribution.json (every patch) in OUT/attribution_<label>/. Returns (the summary results.json
    holds: totals per part, completeness, the check and its verdict, the top instruction tokens; the figure)."""
    started = time.perf_counter()
    picks = list(sections.attribution_frames or [len(frames.episode_items(episode)) // 2])
    result = attribution.attribute_frames(
        model, frames, episode, picks, attribution.Target(), sections.attribution, seed=spec.seed, sanity=True,
        mode=sections.attribution_mode, ig_steps=sections.attribution_ig_steps,
    )  # fmt: skip
    folder = out / f"attribution_{label}"
    folder.mkdir(parents=True, exist_ok=True)
    atomic_write_json(folder / "attribution.json", result)
    figure = attribution_figure(
        result, attribution.frame_observation(frames, episode, picks).images, label, out
    )
    passed, verdict = randomisation_verdict(result["randomisation"])
    rows = []
    for row in result["frames"]:
        language = np.asarray(row["language"])
        top = np.argsort(-np.abs(language))[:TOP_TOKENS]
        rows.append(
            {k: v for k, v in row.items() if k not in ("cameras", "tokens", "language")}
            | {
                "top_tokens": [
                    {"position": int(i), "token": row["tokens"][i], "value": float(language[i])} for i in top
                ]
            }
        )
    summary = {k: v for k, v in result.items() if k not in ("frames", "randomisation")}
    return summary | {
        "frames": rows,
        "randomisation": {
            k: (float(v) if np.isfinite(v) else None) for k, v in result["randomisation"].items()
        }
        | {"passed": passed, "verdict": verdict},
        "folder": folder.name,
        "seconds": time.perf_counter() - started,
    }, figure


def attribution_figure(result: dict, images: torch.Tensor, label: str, out: Path) -> str:
    """One row per frame: each camera with its patch attributions over the image (signed: red pushes the target
    up; rollout: mass), then the instruction tokens' and the state's attributions as bars."""
    plt = _plt()
    signed = result["method"] != "rollout"
    g, rows = result["patch_grid"], result["frames"]
    V = max(len(r["cameras"]) for r in rows)
    fig, axes = plt.subplots(
        len(rows), V + 1, figsize=(2.6 * V + 5, 2.6 * len(rows)), squeeze=False, width_ratios=[1] * V + [2]
    )
    for i, row in enumerate(rows):
        for v in range(V):
            axes[i, v].axis("off")
        for v, (camera, patches) in enumerate(row["cameras"].items()):
            heat = np.asarray(patches, np.float32).reshape(g, g)
            lim = float(np.abs(heat).max()) or 1.0
            rgb = ((images[i, v].permute(1, 2, 0).float().cpu().numpy() + 1) / 2).clip(0, 1)
            axes[i, v].imshow(rgb, extent=(0, g, g, 0))
            axes[i, v].imshow(
                heat, cmap="RdBu_r" if signed else "inferno", alpha=0.55, extent=(0, g, g, 0),
                interpolation="nearest", vmin=-lim if signed else 0, vmax=lim,
            )  # fmt: skip
            axes[i, v].set_title(f"{camera}, frame {row['frame']}", fontsize=8)
        names = [*row["tokens"], *(["[state]"] if row["state"] is not None else [])]
        values = [*row["language"], *([row["state"]] if row["state"] is not None else [])]
        ax = axes[i, V]
        ax.bar(range(len(values)), values, color=["#d62728" if x > 0 else "#1f77b4" for x in values])
        ax.set_xticks(range(len(names)), [json.dumps(n)[1:-1] for n in names], rotation=70, fontsize=6)
        ax.set_title("instruction tokens and state", fontsize=8)
    fig.suptitle(f"{label}: {result['method']} attribution of the chunk's sum", fontsize=9)
    return _save(fig, out, f"{label}_attribution")


def sae_place(model: Pi0Model, text: str):
    """The SAE's `probes.sae.Place` on `model`, or the sentence that says why the section is left out (a skill
    place on a head partition without skill heads). A bad place is a UserError, before any extraction."""
    kind, _ = sae.place_syntax(text)
    if kind == "skill" and "skill" not in head_groups(model.guidance, model.config.expert.num_heads):
        return f"--sae-place {text}: the model's head partition has no skill heads; pass --sae-place expert.L.residual"
    return sae.resolve_place(model, text)


def sae_section(
    model: Pi0Model, frames, session: Session, episodes: list[int], spec: ExtractSpec, sections: Sections,
    place, label: str, out: Path,
) -> dict:  # fmt: skip
    """A TopK SAE (`probes.sae`) on `place` over the report's records (`collect` with the report's spec: the
    extraction's cached records, no second pass), saved in OUT/sae_<label>/; results.json holds its sae.json
    less the per-feature list, with the top features by each label correlation the data allow."""
    if isinstance(place, str):
        return {"skipped": place}
    if len(episodes) < 2:
        return {
            "skipped": f"the SAE holds out whole episodes and needs at least 2, the report has {len(episodes)}; "
            "pass more --episodes"
        }
    started = time.perf_counter()
    acts = sae.collect(model, frames, session, place, episodes, spec)
    config = sae.SAEConfig(
        width=sections.sae_width, k=sections.sae_k, steps=sections.sae_steps, seed=spec.seed
    )
    trained, report = sae.analyse(model, frames, acts, config)
    folder = out / f"sae_{label}"
    sae.save(folder, trained, acts.place, report)
    labels = [key for key in ("skill", "object_mass", "task") if key in report["features"][0]]
    top = {key: top_features(report["features"], key) for key in labels}
    summary = {k: v for k, v in report.items() if k not in ("features", "loss_curve")}
    return summary | {"top_features": top, "folder": folder.name, "seconds": time.perf_counter() - started}


def top_features(features: list[dict], key: str) -> list[dict]:
    """The `TOP_FEATURES` SAE features of largest |r| with label `key` (skill, object_mass, task: a float r or
    {r, class}), each with its firing rate and 3 top frames; features that never vary (r None) are left out."""
    scored = [
        (f, f[key] if isinstance(f[key], float) else f[key]["r"]) for f in features if f[key] is not None
    ]
    scored.sort(key=lambda fr: -abs(fr[1]))
    return [
        {"feature": f["feature"], "rate": f["rate"], "r": r}
        | ({"class": f[key]["class"]} if isinstance(f[key], dict) else {})
        | {"top_frames": f["top_frames"][:3]}
        for f, r in scored[:TOP_FEATURES]
    ]


def analyse(
    label: str,
    path: str | Path,
    data: str | Path,
    session: Session,
    out: Path,
    spec: ExtractSpec,
    step: str | int,
    episodes: Sequence[int] | None,
    keyframe_episode: int,
    tsne_method: str,
    progress: bool,
    tokenizer: str | Path | None = None,
    device=None,
    dtype=None,
    sections: Sections = Sections(),
) -> dict:
    """Every probe on one checkpoint (`tokenizer`: an official checkpoint's SentencePiece model; `device`,
    `dtype`: its placement, `load_model`; `sections`: the head scan, attribution and SAE settings); returns its
    results.json section (figure names included)."""
    path = resolve(path)
    model = load_model(session, path, tokenizer, device, dtype)
    frames = open_frames(data, model)
    num_steps = 1 if spec.steps == "first" else spec.num_steps or model.config.num_steps
    if isinstance(step, int) and not 0 <= step < num_steps:  # said before the extraction, not after it
        raise UserError(
            f"step {step} is past the {num_steps} denoising steps recorded; pass 0..{num_steps - 1}"
        )
    place = check_sections(model, frames, sections, keyframe_episode)
    started = time.perf_counter()
    records = extract(model, frames, session, spec, episodes=episodes, step=step, progress=progress)
    extract_seconds = time.perf_counter() - started
    if keyframe_episode not in [r.episode for r in records]:
        raise UserError(
            f"keyframe episode {keyframe_episode} is not among the extracted episodes "
            f"{[r.episode for r in records]}; pass one of them"
        )
    g = model.guidance
    missing = missing_labels(frames.source, frames.cameras)
    cameras = [camera_name(k) if k else f"slot {v}" for v, k in enumerate(frames.cameras)]
    attention = attention_measures(records, g, token_types(model.key_layout()), cameras)
    if "object" in missing:
        table = {"missing": missing["object"]}
        ranking = {"by": "attention entropy over the joint keys, lowest first", "because": missing["object"]}
        ranked, measure = attention["per_head"], "entropy"
        heads_figure = head_heatmaps(records, attention, label, out, LABEL_FREE_PANELS)
    else:
        table = grounding(records, g)
        ranking = {"by": "object mass inside the mask, highest first", "because": None}
        ranked, measure = table["per_head"], "mass"
        heads_figure = head_heatmaps(records, table, label, out)
    skill_section = {"missing": missing.get("skill")}
    ranking["top"] = [{k: r[k] for k in ("layer", "head", "group", measure)} for r in ranked[:5]]
    dec = decoupling(records, g, method=tsne_method, seed=spec.seed)
    figures = {"heads": heads_figure, "tsne": embedding_figure(dec, label, out)}
    if "skill" not in missing or all(r.skill_logits is not None for r in records):
        names = skill_names(frames.source.root)
        figures["skills"] = skill_timeline(records, keyframe_episode, model, names, label, out)
    figures["keyframes"], picks = keyframe_grid(
        model, frames, next(r for r in records if r.episode == keyframe_episode), label, out
    )
    extracted, beyond = [r.episode for r in records], {}
    if sections.headscan is not None:
        beyond["headscan"], figures["headscan"] = headscan_section(
            model, frames, session, extracted, spec, sections, label, out
        )
    if sections.attribution is not None:
        beyond["attribution"], figures["attribution"] = attribution_section(
            model, frames, keyframe_episode, spec, sections, label, out
        )
    if sections.sae_place is not None:
        beyond["sae"] = sae_section(model, frames, session, extracted, spec, sections, place, label, out)
    return {
        "checkpoint": {
            "path": str(path),
            "id": session.bind_checkpoint(path),
            "variant": g.variant,
            "guided_layers": list(model.guided_layers),
            "probe_layers": list(probe_layers(g, model.config.expert.depth)),
            "head_groups": head_groups(g, model.config.expert.num_heads),
        },
        "extraction": {
            "episodes": [r.episode for r in records],
            "frames": sum(r.num_frames for r in records),
            "seconds": extract_seconds,
        },
        "missing": missing,
        "grounding": table,
        "attention": attention,
        "head_ranking": ranking,
        "skill_probe": skill_section if "skill" in missing else skill_probes(records, g, seed=spec.seed),
        "skill_head": skill_section if "skill" in missing and g.uses_skill else skill_head(records),
        "decoupling": _jsonable(dec),
        "keyframes": {"episode": keyframe_episode, "frames": picks},
        **beyond,
        "figures": figures,
    }


def check_sections(model: Pi0Model, frames, sections: Sections, keyframe_episode: int):
    """What `sections` asks of `model` and `frames`, checked before the extraction (a pi0 head scan of a model
    without a factor branch, a closed loop the suite cannot run, a frame past the keyframe episode, a bad SAE
    place: each one UserError); returns the SAE's place (`sae_place`), or None without the SAE."""
    if sections.headscan is not None:
        headscan.cells(model, sections.headscan)  # its own sentence for --headscan pi0 on a plain pi0
        if sections.headscan_top_k is not None:
            from guidedvla.rollout import check_suite_fit
            from probes.sweep import dataset_tasks

            check_suite_fit(frames_processor(frames))
            dataset_tasks(frames.source)  # the closed loop rolls out the dataset's suite tasks
    if sections.attribution_frames and keyframe_episode in frames.episodes:
        T = len(frames.episode_items(keyframe_episode))
        bad = [t for t in sections.attribution_frames if t >= T]
        if bad:
            raise UserError(
                f"--attribution-frames {bad[0]} is out of range: keyframe episode {keyframe_episode} has frames "
                f"0..{T - 1}"
            )
    return None if sections.sae_place is None else sae_place(model, sections.sae_place)


def build_report(
    checkpoint: str | Path,
    data: str | Path | Dataset,
    out: str | Path,
    *,
    compare: str | Path | None = None,
    session_dir: str | Path | None = None,
    spec: ExtractSpec | None = None,
    step: str | int = "first",
    episodes: Sequence[int] | None = None,
    keyframe_episode: int | None = None,
    tsne_method: str = DEFAULT_TSNE,
    progress: bool = True,
    tokenizer: str | Path | None = None,
    device=None,
    dtype=None,
    sections: Sections | None = None,
) -> dict:
    """Write OUT/report.html, OUT/results.json and the figures for checkpoint A (and B with `compare`), every
    probe read at denoising `step` of the session's records (`EpisodeRecord.at`); returns the results dict.
    `tokenizer`: the SentencePiece model of an official GuidedVLA checkpoint among them (`load_checkpoint`);
    `sections`: the head scan, attribution and SAE sections (default `Sections()`: all three)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    spec = spec or ExtractSpec()
    session = Session.open(session_dir or out / "session", create=True)
    data = open_dataset(data, cache_episodes=1)  # v3.0 or v2.1; an opened Dataset keeps its camera mapping
    dataset_id = session.bind_dataset(data.root)
    if keyframe_episode is None:
        keyframe_episode = episodes[0] if episodes else 0
    sections = sections or Sections()
    checkpoints = [(label, path) for label, path in (("A", checkpoint), ("B", compare)) if path is not None]
    for _, path in checkpoints:  # what the sections ask of B said before A's extraction, not after it
        model = load_model(session, resolve(path), tokenizer, device, dtype)
        check_sections(model, open_frames(data, model), sections, keyframe_episode)
    models = {}
    for label, path in checkpoints:
        models[label] = analyse(
            label, path, data, session, out, spec, step, episodes, keyframe_episode, tsne_method, progress,
            tokenizer, device, dtype, sections,
        )  # fmt: skip
    sweeps = sweep_rows(session)
    sweep_figures = {name: sweep_figure(name, rows, out) for name, rows in sweeps.items()}
    results = {
        "schema": RESULTS_SCHEMA,
        "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "dataset": {
            "path": str(data.root),
            "id": dataset_id,
            "version": data.version,
            "cameras": data.camera_map,
        },
        "extraction": dataclasses.asdict(spec) | {"step": step},
        "session": str(session.root),
        "models": models,
        "sweeps": sweeps,
        "sweep_slopes": {name: slope_test(rows) for name, rows in sweeps.items()},
        "figures": {"sweeps": sweep_figures},
    }
    atomic_write_json(out / "results.json", results)
    atomic_write_text(out / "report.html", render_html(results, out))
    return results


# --- HTML --------------------------------------------------------------------------------------------------------


def _img(out: Path, name: str, alt: str) -> str:
    data = base64.b64encode((out / name).read_bytes()).decode()
    alt = html.escape(alt)
    return (
        f'<figure><img alt="{alt}" src="data:image/png;base64,{data}"><figcaption>{alt}</figcaption></figure>'
    )


def _table(rows: list[dict], columns: list[str]) -> str:
    def cell(v):
        return f"{v:.3f}" if isinstance(v, float) else html.escape(str(v))

    head = "".join(f"<th>{html.escape(c)}</th>" for c in columns)
    body = "".join("<tr>" + "".join(f"<td>{cell(r.get(c))}</td>" for c in columns) + "</tr>" for r in rows)
    return f"<table><tr>{head}</tr>{body}</table>"


def _probe_rows(section: dict) -> list[dict]:
    return [
        {
            "features": r["features"],
            "soft acc": r["linear_kl"]["soft_accuracy"],
            "soft chance": r["linear_kl"]["chance"],
            "soft shuffled": r["linear_kl"]["shuffled"],
            "logreg acc": r["logreg"]["accuracy"],
            "logreg chance": r["logreg"]["chance"],
            "logreg shuffled": r["logreg"]["shuffled"],
        }
        for r in section["rows"]
    ]


def _missing(sentence: str) -> str:
    return f"<p><em>{html.escape(sentence)}.</em></p>"


def _attention_rows(rows: list[dict]) -> list[dict]:
    """`attention_measures` rows with their camera masses as columns (None: the camera fills no frame)."""
    return [
        {k: v for k, v in r.items() if k not in ("mass_camera", "layers")}
        | {f"mass {c}": "-" if v is None else v for c, v in r["mass_camera"].items()}
        for r in rows
    ]


def _interval(name: str, iv: dict) -> dict:
    return {name: iv["mean"], f"{name} lo": iv["ci95"][0], f"{name} hi": iv["ci95"][1]}


def _knockout_rows(rows: list[dict], first: tuple[str, ...]) -> list[dict]:
    return [
        {k: str(r[k]) if k == "layer" else r[k] for k in first}
        | _interval("to original", r["to_original"])
        | _interval("to expert change", r["to_expert_change"])
        for r in rows
    ]


def _loop_row(r: dict, first: tuple[str, ...]) -> dict:
    """A closed-loop knockout row for the page (McNemar p and the power line where the row has them)."""
    return (
        {k: str(r[k]) if k == "heads" else r[k] for k in first}
        | {k: r[k] for k in ("scenes", "success_original", "success_knockout")}
        | _interval("difference", r["difference"])
        | {k: r[k] for k in ("original_only", "knockout_only", "mcnemar_p", "power") if k in r}
    )


def _headscan_html(hs: dict, label: str, out: Path, figure: str) -> str:
    """The head scan: heat map, the top heads and every head (95% intervals), head groups, the closed loop."""
    o = hs["original"]["to_expert"]
    t = hs["timing"]
    parts = [
        f"<h3>Causal head scan ({html.escape(hs['mode'])} knockout, open loop)</h3>",
        f"<p>{hs['frames']} frames (stride {hs['stride']} over episodes {hs['episodes']}), {hs['num_steps']} "
        f"denoising steps, the same noise with and without each knockout. Distances: {html.escape(hs['space'])}; "
        f"intervals: {html.escape(hs['interval'])}. The original chunk's distance to the expert action: "
        f"{o['mean']:.4f} [{o['ci95'][0]:.4f}, {o['ci95'][1]:.4f}]. {t['cells_computed']} cells computed, "
        f"{t['cells_cached']} read back from the session, {hs['seconds']:.1f} s.</p>",
        _img(out, figure, f"{label}: layer x head knockout effect"),
    ]
    rows = _knockout_rows(hs["rows"], ("layer", "head", "group"))
    columns = list(rows[0])
    parts.append(f"<h4>Top {min(TOP_HEADS, len(rows))} heads by distance to the original chunk</h4>")
    parts.append(_table(rows[:TOP_HEADS], columns))
    parts.append(f"<details><summary>every head ({len(rows)})</summary>{_table(rows, columns)}</details>")
    groups = [
        r | {"layers": str(r["layers"])} for r in _knockout_rows(hs["groups"], ("group", "layers", "heads"))
    ]
    parts.append("<h4>Head groups, knocked out together over the group layers</h4>")
    parts.append(_table(groups, list(groups[0])) if groups else "")
    if "closed_loop" in hs:
        cl = hs["closed_loop"]
        parts.append(
            f"<h4>Closed loop: {cl['episodes_per_task']} scenes per task of {html.escape(', '.join(cl['tasks']))}, "
            "each knockout paired with the original by scene and noise</h4>"
            f"<p>difference = knockout - original success; {html.escape(cl['interval'])}; discordant scenes: "
            "original_only (the knockout failed where the original succeeded) and knockout_only.</p>"
        )
        for title, rows, first in (
            ("top heads", cl["rows"], ("layer", "head", "group")),
            ("head groups", cl.get("groups", []), ("group", "heads")),
        ):
            loop = [_loop_row(r, first) for r in rows]
            if loop:
                parts.append(
                    f"<h4>{title}</h4>" + _table(loop, list(dict.fromkeys(k for r in loop for k in r)))
                )
    return "\n".join(parts)


def _attribution_html(at: dict, label: str, out: Path, figure: str) -> str:
    """Attribution: the method and baselines, per frame the totals per part, completeness, the top tokens; the
    randomisation check's verdict in one sentence; the overlay figure."""
    target = ", ".join(f"{k} {v}" for k, v in at["target"].items())
    parts = [
        f"<h3>Attribution ({html.escape(at['method'])}, {html.escape(at['mode'])}) of the chunk on episode "
        f"{at['episode']}</h3>",
        f"<p>target: {html.escape(target)} of the normalised chunk; baselines: "
        f"{html.escape('; '.join(f'{k} {v}' for k, v in at.get('baselines', {}).items()) or 'none (rollout)')}; "
        f"{at['seconds']:.1f} s.</p>",
        f"<p><strong>{html.escape(at['randomisation']['verdict'])}</strong></p>",
    ]
    rows = []
    for r in at["frames"]:
        row = {"frame": r["frame"]} | r["totals"]
        if at["method"] == "ig":
            row |= {k: r[k] for k in ("target", "baseline_target", "attribution_sum", "completeness_error")}
        row["top tokens"] = ", ".join(f"{t['token']} {t['value']:+.3g}" for t in r["top_tokens"])
        rows.append(row)
    parts.append(_table(rows, list(dict.fromkeys(k for r in rows for k in r))))
    if at["method"] == "ig":
        parts.append(
            "<p>completeness_error = |attribution_sum - (target - baseline_target)| / |target - baseline_target|"
            " (integrated gradients: 0 up to the quadrature's error).</p>"
        )
        worst = max((r["completeness_error"] for r in at["frames"]), default=0.0)
        if worst > COMPLETENESS_LIMIT:
            parts.append(
                f"<p><strong>completeness is off by {worst:.1%} (over {COMPLETENESS_LIMIT:.0%}): the attributions "
                f"do not add up to the target's change; rerun with more --attribution-ig-steps than "
                f"{at['ig_steps']}, or with --attribution-mode step.</strong></p>"
            )
    parts.append(
        _img(out, figure, f"{label}: attribution over the cameras, the instruction tokens and state")
    )
    return "\n".join(parts)


SAE_LABELS = {"skill": "skill id", "object_mass": "object heads' mass in the mask", "task": "task"}


def _sae_html(section: dict) -> str:
    """The SAE: reconstruction, the flow-matching loss with it in place, dead features, the top features by
    label correlation with their top frames, and a sentence per label the data lack."""
    if "skipped" in section:
        return "<h3>Sparse autoencoder</h3>" + _missing(section["skipped"])
    c, ve, fm, dead = section["config"], section["variance_explained"], section["fm_loss"], section["dead"]
    tokens, episodes = section["tokens"], section["episodes"]
    recovered = "-" if fm["recovered"] is None else f"{fm['recovered']:.3f}"
    parts = [
        f"<h3>Sparse autoencoder on {html.escape(section['place'])} (TopK, width {c['width']}, k {c['k']}, "
        f"{c['steps']} steps)</h3>",
        f"<p>{html.escape(section['activation'])}: {tokens['train']} training tokens of dim {section['dim']} "
        f"(episodes {episodes['train']}), {tokens['test']} held out (episodes {episodes['test']}); trained in "
        f"{section['train_seconds']:.1f} s, section {section['seconds']:.1f} s.</p>",
        _table(
            [
                {
                    "variance explained (train)": ve["train"],
                    "variance explained (held out)": ve["test"],
                    "FM loss clean": fm["clean"],
                    "FM loss with SAE": fm["sae"],
                    "FM loss mean-ablated": fm["mean_ablation"],
                    "loss recovered": recovered,
                    "dead (training)": dead["training"],
                    "never fired": dead["never_fired"],
                    "L0": section["l0"],
                }
            ],
            [
                "variance explained (train)",
                "variance explained (held out)",
                "FM loss clean",
                "FM loss with SAE",
                "FM loss mean-ablated",
                "loss recovered",
                "dead (training)",
                "never fired",
                "L0",
            ],
        ),  # fmt: skip
        f"<p>flow-matching loss on {fm['frames']} held-out frames, the same noise and times in each run; loss "
        "recovered = (mean-ablated - SAE) / (mean-ablated - clean).</p>",
    ]
    for key, rows in section["top_features"].items():
        table = [
            {k: v for k, v in r.items() if k != "top_frames"}
            | {
                "top frames": ", ".join(
                    f"{f['episode']}:{f['frame']} ({f['activation']:.2f})" for f in r["top_frames"]
                )
            }
            for r in rows
        ]
        parts.append(
            f"<h4>Top features by correlation with the {SAE_LABELS[key]} (r; top frames episode:frame)</h4>"
        )
        parts.append(_table(table, list(dict.fromkeys(k for r in table for k in r))) if table else "")
    for key, sentence in section["missing"].items():
        parts.append(_missing(f"{sentence}: the SAE's {key} correlations are left out"))
    return "\n".join(parts)


def render_html(results: dict, out: Path) -> str:
    """A self-contained page (inline CSS, base64 images) for `results`."""
    parts = [
        "<!doctype html><html><head><meta charset='utf-8'><title>GuidedVLA probe report</title><style>",
        "body{font-family:sans-serif;margin:2em;max-width:1200px}table{border-collapse:collapse;margin:1em 0;"
        "font-size:12px}td,th{border:1px solid #ccc;padding:2px 6px;text-align:right}th{background:#eee}"
        "img{max-width:100%}figure{margin:1em 0}figcaption{font-size:12px;color:#555}</style></head><body>",
        "<h1>GuidedVLA probe report</h1>",
        f"<p>dataset {html.escape(results['dataset']['path'])} (id {results['dataset']['id'][:12]}), "
        f"extraction {html.escape(json.dumps(results['extraction']))}, created {results['created']}</p>",
    ]
    for label, m in results["models"].items():
        ck, gr = m["checkpoint"], m["grounding"]
        parts.append(f"<h2>{label}: {html.escape(ck['path'])} ({ck['variant']})</h2>")
        parts.append(f"<p>{m['extraction']['frames']} frames of episodes {m['extraction']['episodes']}</p>")
        parts.append(f"<h3>Object grounding by head group (layers {ck['probe_layers']})</h3>")
        if "missing" in gr:
            parts.append(_missing(f"{gr['missing']}: object grounding needs them"))
        else:
            parts.append(
                f"<p>{gr['frames']} frames with a labelled mask; chance mass (uniform attention) "
                f"{gr['mask_fraction']:.3f}</p>" + _table(gr["per_group"], ["group", "heads", "mass", "hit"])
            )
        ranking = m["head_ranking"]
        parts.append(f"<h3>Heads ranked by {html.escape(ranking['by'])}</h3>")
        if ranking["because"]:
            parts.append(_missing(f"{ranking['because']}: the ranking needs no labels"))
        parts.append(_img(out, m["figures"]["heads"], f"{label}: per-head measures of the ranking"))
        attention = _attention_rows(m["attention"]["per_group"])
        parts.append("<h4>Label-free: entropy (nats), mass per token type and camera, by head group</h4>")
        parts.append(_table(attention, list(attention[0])) if attention else "")
        if "missing" in gr:
            rows = _attention_rows(m["attention"]["per_head"])
            columns = list(rows[0])
        else:
            rows, columns = gr["per_head"], ["layer", "head", "group", "place", "mass", "hit"]
        parts.append(f"<details><summary>every head, ranked by {html.escape(ranking['by'])}</summary>")
        parts.append(_table(rows, columns) + "</details>")
        parts.append("<h3>Skill probes (held-out episodes)</h3>")
        sh, probe = m["skill_head"], m["skill_probe"]
        if sh and "missing" not in sh:
            parts.append(
                f"<p>skill head: soft accuracy {sh['soft_accuracy']:.3f}, top-1 {sh['top1']:.3f}</p>"
            )
        if "missing" in probe:
            parts.append(_missing(f"{probe['missing']}: the skill probes and the head's score need them"))
        else:
            parts.append(_table(_probe_rows(probe), list(_probe_rows(probe)[0])))
        if "skills" in m["figures"]:
            parts.append(_img(out, m["figures"]["skills"], f"{label}: predicted skill distribution"))
        if "depth" in m["missing"]:
            parts.append(_missing(f"{m['missing']['depth']}: the keyframes show no depth rows"))
        d = m["decoupling"]
        parts.append(
            f"<h3>Decoupling</h3><p>silhouette {d['silhouette']:.3f}, kNN accuracy of the head group "
            f"{d['knn_accuracy']:.3f} (chance {d['knn_chance']:.3f}) on {d['points']} head outputs</p>"
        )
        parts.append(_img(out, m["figures"]["tsne"], f"{label}: head outputs coloured by head group"))
        parts.append(_img(out, m["figures"]["keyframes"], f"{label}: keyframes"))
        if "headscan" in m:
            parts.append(_headscan_html(m["headscan"], label, out, m["figures"]["headscan"]))
        if "attribution" in m:
            parts.append(_attribution_html(m["attribution"], label, out, m["figures"]["attribution"]))
        if "sae" in m:
            parts.append(_sae_html(m["sae"]))
    if results["sweeps"]:
        parts.append("<h2>Factor-quality sweeps</h2>")
        for name, rows in results["sweeps"].items():
            table = [
                {
                    "level": r["level"],
                    "quality": r["quality"]["value"],
                    "success": r["success"],
                    "ci low": r["ci"][0],
                    "ci high": r["ci"][1],
                    "episodes": r["episodes"],
                }
                for r in rows
            ]
            parts.append(f"<h3>{html.escape(name)}</h3>" + _table(table, list(table[0])))
            parts.append(f"<p>{html.escape(results['sweep_slopes'][name]['verdict'])}</p>")
            parts.append(_img(out, results["figures"]["sweeps"][name], f"sweep {name}"))
    parts.append("</body></html>")
    return "\n".join(parts)
