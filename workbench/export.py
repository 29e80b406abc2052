"""Exports of one episode: a rerun `.rrd` (cameras with overlays and masks, depth, the lifted point cloud, the
predicted and expert trajectories, actions and per-frame scalars, with a blueprint laying them out) checked by
`rerun rrd verify`, and keyframe-grid PNGs in the style of the paper's figures (rows: views, columns: frames)."""

from __future__ import annotations

import dataclasses
import os
import subprocess
import tempfile
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

from guidedvla.atomic import atomic_path, move_into_place, temp_path_for
from workbench import lift, overlay
from workbench.analysis import frame_object_mass, skill_probs

POINT_STRIDE = 2  # every other pixel in each direction: a quarter of the points keeps the .rrd small


def export_rrd(ui, e: int, path: Path, progress=None) -> Path:
    """Write episode e, as the primary checkpoint sees it under the current overlay settings, to `path`."""
    import rerun as rr
    import rerun.blueprint as rrb

    episode = ui.episode(e)
    handle = ui.models[0]
    # the frames analysed, read before the record: a frame analysed during the export is left out, never logged
    # from the placeholder zeros a partial record holds for it
    analysed = [ui.analysed(0, e, t) for t in range(episode.length)]
    rec = ui.record(0, e)
    view = dataclasses.replace(ui.view, episode=e)
    cams = handle.cameras
    camera = None
    if episode.depth is not None:
        H, W = episode.depth.shape[1:]
        camera = lift.front_camera(W, H, ui.source.dataset.info)
    eye = None
    if camera is not None:  # the 3D view starts behind and above the front camera, looking where it looks
        eye = rrb.EyeControls3D(
            position=camera.position - 0.35 * camera.forward + 0.25 * camera.up,
            look_target=camera.position + 0.8 * camera.forward,
            eye_up=(0.0, 0.0, 1.0),
        )
    blueprint = rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                *[rrb.Spatial2DView(origin=f"cameras/{c}", name=c) for c in cams],
                rrb.Spatial2DView(origin="depth", name="front depth"),
            ),
            rrb.Spatial3DView(origin="world", name="3D", eye_controls=eye),
            rrb.Vertical(
                rrb.TimeSeriesView(origin="actions", name="actions"),
                rrb.TimeSeriesView(origin="metrics", name="metrics"),
            ),
            column_shares=[1, 2, 1],
        ),
        collapse_panels=True,
    )
    stream = rr.RecordingStream("guidedvla-workbench", recording_id=f"{handle.name}-episode-{e}")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temp_path_for(path)  # a name `guidedvla sessions gc` removes if this process dies mid-export
    stream.save(str(tmp), default_blueprint=blueprint)
    try:
        _log_episode(stream, ui, e, episode, handle, rec, analysed, view, camera, progress)
    except BaseException:  # cancelled or failed: no half-written recording is left behind
        stream.disconnect()
        tmp.unlink(missing_ok=True)
        raise
    stream.flush()
    stream.disconnect()
    return move_into_place(tmp, path)


def _log_episode(stream, ui, e, episode, handle, rec, analysed, view, camera, progress) -> None:
    """Every frame of episode e into `stream` (`progress(done, total)` after each; it may raise to stop)."""
    import rerun as rr

    cams = handle.cameras
    if camera is not None:
        H, W = episode.depth.shape[1:]
    stream.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    if camera is not None:
        stream.log(
            "world/front",
            rr.Transform3D(translation=camera.position, mat3x3=camera.rotation),
            rr.Pinhole(
                image_from_camera=camera.intrinsics, width=W, height=H, camera_xyz=rr.ViewCoordinates.RDF
            ),
            static=True,
        )
    stream.log("metrics/instruction", rr.TextDocument(episode.info.instruction), static=True)
    dims = ["dx", "dy", "dz", "grip"][: episode.actions.shape[1]]
    A = handle.model.config.action_horizon
    probs = None if rec is None else skill_probs(rec, view.step)  # [T, C], once for the episode
    for t in range(episode.length):
        stream.set_time("frame", sequence=t)
        stream.set_time("time", duration=t / ui.source.fps)
        frame_view = dataclasses.replace(view, frame=t)
        mass = frame_object_mass(rec, handle, t, view.step) if analysed[t] else None  # [V], every camera
        for v, cam in enumerate(cams):
            rgb = episode.cameras[cam][t]
            stream.log(f"cameras/{cam}/rgb", rr.Image(rgb).compress(jpeg_quality=90))
            heat = ui.renderer.heat(0, v, frame_view)
            if heat is not None:
                heat01 = overlay.normalise(heat, view.normalise)
                colours = overlay.colormap_lut(view.colormap)[(heat01 * 255).astype(np.uint8)]
                stream.log(
                    f"cameras/{cam}/attention", rr.Image(colours, opacity=view.opacity, draw_order=1.0)
                )
            if cam in episode.masks:
                stream.log(
                    f"cameras/{cam}/mask",
                    rr.SegmentationImage(episode.masks[cam][t], opacity=0.35, draw_order=2.0),
                )
                if mass is not None:  # the paper's m of the object heads, the part on this camera
                    stream.log(f"metrics/object_mass/{cam}", rr.Scalars(float(mass[v])))
        if camera is not None:
            depth = episode.depth[t]
            stream.log("depth/front", rr.DepthImage(depth, meter=1.0))  # 2D only: the 3D cloud is RGB
            points, pixels = lift.unproject(depth, camera, POINT_STRIDE)
            colours = episode.cameras[cams[0]][t].reshape(-1, 3)[pixels]
            stream.log("world/cloud", rr.Points3D(points, colors=colours, radii=0.003))
        hand = episode.state[:, :3]
        strips, colours = [hand[t : t + A + 1]], [(40, 200, 80)]
        if analysed[t] and rec.actions is not None:
            strips.append(lift.chunk_trajectory(hand[t], rec.actions[t]))
            colours.append((255, 140, 0))
            for d, name in enumerate(dims):
                stream.log(f"actions/predicted/{name}", rr.Scalars(float(rec.actions[t, 0, d])))
            if probs is not None:
                stream.log("metrics/skill/confidence", rr.Scalars(float(probs[t].max())))
                stream.log("metrics/skill/predicted", rr.Scalars(float(probs[t].argmax())))
        for d, name in enumerate(dims):
            stream.log(f"actions/expert/{name}", rr.Scalars(float(episode.actions[t, d])))
        if episode.skill_ids is not None:
            stream.log("metrics/skill/label", rr.Scalars(float(episode.skill_ids[t])))
        stream.log(
            "world/trajectory",
            rr.LineStrips3D([s for s in strips if len(s) > 1], colors=colours, radii=0.003),
        )
        if progress is not None:
            progress(t + 1, episode.length)


def rerun_binary() -> Path:
    import rerun_cli

    return Path(rerun_cli.__file__).parent / "rerun"


def verify_rrd(path: Path) -> tuple[bool, str]:
    """Run `rerun rrd verify PATH` (analytics and config kept out of $HOME); (ok, its last line)."""
    with tempfile.TemporaryDirectory(prefix="rerun-home-") as home:
        env = dict(os.environ, HOME=home, XDG_CONFIG_HOME=f"{home}/config", XDG_DATA_HOME=f"{home}/data")
        done = subprocess.run(
            [str(rerun_binary()), "rrd", "verify", str(path)],
            capture_output=True,
            text=True,
            env=env,
            timeout=120,
        )
    lines = [line for line in (done.stdout + done.stderr).splitlines() if line.strip()]
    return done.returncode == 0, lines[
        -1
    ].strip() if lines else ""  # the verdict, without the first-run banner


def keyframe_grid(ui, e: int, path: Path, columns: int = 6, group: str | None = None) -> Path:
    """A PNG grid: one column per keyframe (evenly spaced), one row per camera of every loaded checkpoint, each
    tile the RGB with the `group`'s attention (default: the group on screen) and the mask outline."""
    episode = ui.episode(e)
    frames = np.linspace(0, episode.length - 1, columns).round().astype(int)
    base = dataclasses.replace(ui.view, episode=e, group=group or ui.view.group, head="mean")
    rows = []
    for m, handle in enumerate(ui.models):
        for v, cam in enumerate(handle.cameras):
            views = [dataclasses.replace(base, frame=int(t)) for t in frames]
            rows.append((f"{handle.name} · {cam}", [ui.renderer.frame_image(m, v, view) for view in views]))
    tile = rows[0][1][0].shape[0]
    label_w, head_h = 150, 22
    canvas = Image.new("RGB", (label_w + columns * tile, head_h + len(rows) * tile), "white")
    draw = ImageDraw.Draw(canvas)
    draw.text((4, 4), f"{base.group} heads", fill="black")
    for c, t in enumerate(frames):
        draw.text((label_w + c * tile + 4, 4), f"t = {t}", fill="black")
    for r, (label, tiles) in enumerate(rows):
        draw.text((4, head_h + r * tile + tile // 2), label, fill="black")
        for c, image in enumerate(tiles):
            canvas.paste(Image.fromarray(image), (label_w + c * tile, head_h + r * tile))
    with atomic_path(path) as tmp:
        canvas.save(tmp, format="PNG")
    return path
