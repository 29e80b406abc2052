"""Scripted probe report: `guidedvla-probe report --ckpt A [--compare B] --data DIR --out DIR`.

Writes into OUT: `results.json` (keys in the README's "Probe reports" section), one PNG per figure, and
`report.html`, which embeds the PNGs (base64) and needs nothing else to open. Extractions are cached in a
session (OUT/session unless given), so a second report over the same checkpoints and dataset only redraws, and
the workbench opened on that session reads the same records; sweep curves are drawn for every sweep the session
holds.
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
from probes.embed import DEFAULT_TSNE, decoupling
from probes.extract import (
    SKILL_KEY,
    ExtractSpec,
    StepRecord,
    extract,
    load_model,
    missing_labels,
    open_frames,
    skill_names,
    token_types,
)
from probes.grounding import GROUPS, attention_measures, grounding, head_groups, probe_layers
from probes.skill import fit_linear_probe, skill_features, skill_head, skill_probes
from probes.sweep import sweep_rows
from sessions import Session, atomic_path, atomic_write_json, atomic_write_text

RESULTS_SCHEMA = "guidedvla-probe-report/1"
GROUP_COLOURS = {"object": "#e6b400", "skill": "#2ca02c", "depth": "#1f77b4", "free": "#9a9a9a"}
KEYFRAMES = 7  # paper appendix: 7 stages of an episode per figure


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


def predicted_skills(
    records: Sequence[StepRecord], episode: int, model: Pi0Model
) -> tuple[np.ndarray, str]:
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
) -> dict:
    """Every probe on one checkpoint (`tokenizer`: an official checkpoint's SentencePiece model; `device`,
    `dtype`: its placement, `load_model`); returns its results.json section (figure names included)."""
    path = resolve(path)
    model = load_model(session, path, tokenizer, device, dtype)
    frames = open_frames(data, model)
    num_steps = 1 if spec.steps == "first" else spec.num_steps or model.config.num_steps
    if isinstance(step, int) and not 0 <= step < num_steps:  # said before the extraction, not after it
        raise UserError(f"step {step} is past the {num_steps} denoising steps recorded; pass 0..{num_steps - 1}")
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
        "figures": figures,
    }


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
) -> dict:
    """Write OUT/report.html, OUT/results.json and the figures for checkpoint A (and B with `compare`), every
    probe read at denoising `step` of the session's records (`EpisodeRecord.at`); returns the results dict.
    `tokenizer`: the SentencePiece model of an official GuidedVLA checkpoint among them (`load_checkpoint`)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    spec = spec or ExtractSpec()
    session = Session.open(session_dir or out / "session", create=True)
    data = open_dataset(data, cache_episodes=1)  # v3.0 or v2.1; an opened Dataset keeps its camera mapping
    dataset_id = session.bind_dataset(data.root)
    if keyframe_episode is None:
        keyframe_episode = episodes[0] if episodes else 0
    models = {}
    for label, path in (("A", checkpoint), ("B", compare)):
        if path is not None:
            models[label] = analyse(
                label, path, data, session, out, spec, step, episodes, keyframe_episode, tsne_method, progress,
                tokenizer, device, dtype,
            )
    sweeps = sweep_rows(session)
    sweep_figures = {name: sweep_figure(name, rows, out) for name, rows in sweeps.items()}
    results = {
        "schema": RESULTS_SCHEMA,
        "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "dataset": {"path": str(data.root), "id": dataset_id, "version": data.version, "cameras": data.camera_map},
        "extraction": dataclasses.asdict(spec) | {"step": step},
        "session": str(session.root),
        "models": models,
        "sweeps": sweeps,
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
            parts.append(_img(out, results["figures"]["sweeps"][name], f"sweep {name}"))
    parts.append("</body></html>")
    return "\n".join(parts)
