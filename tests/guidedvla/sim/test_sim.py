"""The built-in suite: real EGL renders, expert episodes written as LeRobot v3 files and read back, masks,
skills, perturbations, preview grids and resumable collection."""

from __future__ import annotations

import json

import numpy as np
import pytest

from guidedvla.cli import main
from guidedvla.data.annotate import soft_skill_labels
from guidedvla.data.batches import FrameDataset
from guidedvla.data.lerobot import LeRobotV3Dataset
from guidedvla.errors import UserError
from guidedvla.sim.collect import collect
from guidedvla.sim.env import CAMERAS, IMAGE_SIZE, SuiteEnv
from guidedvla.sim.expert import MIN_SEGMENT, BranchTracer, make_expert, phase_segments
from guidedvla.sim.perturb import KNOB_TOUCHES, KNOBS, NONE, Perturbation, parse_conditions
from guidedvla.sim.tasks import PUCK_COLOURS, SKILL_ROLE, SKILLS, SUITES, TASKS, resolve_tasks

TASK_PAIR = ["pick-place", "button-press-topdown"]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """2 expert episodes of 2 tasks, collected through the CLI with 2 worker processes."""
    root = tmp_path_factory.mktemp("suite") / "ds"
    args = [
        "collect",
        "--tasks",
        ",".join(TASK_PAIR),
        "--episodes",
        "2",
        "--out",
        str(root),
        "--workers",
        "2",
    ]
    assert main(args) == 0
    return root


def test_suite_names_eight_tasks_covering_every_factor():
    assert len(SUITES["mt8"]) >= 8 and set(SUITES["mt8"]) == set(TASKS)
    factors = {f for t in TASKS.values() for f in t.factors}
    assert {"object", "skill", "depth"} <= factors
    assert [t.name for t in resolve_tasks(tasks="pick-place-v3,drawer-open")] == ["pick-place", "drawer-open"]
    with pytest.raises(UserError, match="--suite 'mt9'"):
        resolve_tasks(suite="mt9")


def test_collected_episodes_read_back_with_every_annotation(dataset):
    ds = LeRobotV3Dataset(dataset)
    assert ds.num_episodes == 4
    meta = [ds.episode(e) for e in range(4)]
    assert [(m["task_name"], m["seed"]) for m in meta] == [(t, s) for t in TASK_PAIR for s in (0, 1)]
    assert all(m["success"] and m["tasks"][0] == m["instruction"] for m in meta)
    assert json.loads((dataset / "meta" / "suite.json").read_text())["skills"] == list(SKILLS)
    episode = ds.read_episode(0)
    T = int(meta[0]["length"])
    assert episode["observation.state"].shape == (T, 4) and episode["action"].shape == (T, 4)
    assert episode["observation.depth"].shape == (T, IMAGE_SIZE, IMAGE_SIZE)
    assert episode["next.success"].tolist() == [False] * (T - 1) + [True]  # episodes end when solved
    table_depth = episode["observation.depth"][0, IMAGE_SIZE // 2, IMAGE_SIZE // 2]
    assert 0.3 < table_depth < 1.5  # metres from the front camera to the table
    for cam in CAMERAS:
        assert ds.read_video(0, f"observation.images.{cam}").shape == (T, IMAGE_SIZE, IMAGE_SIZE, 3)
        assert set(np.unique(episode[f"observation.object_mask.{cam}"])) <= {0, 1}


def test_skill_ids_follow_the_task_phase_order_and_soft_labels_sum_to_one(dataset):
    ds = LeRobotV3Dataset(dataset)
    for e in range(ds.num_episodes):
        task = TASKS[ds.episode(e)["task_name"]]
        ids = ds.read_episode(e, ["observation.skill_id"])["observation.skill_id"]
        segments = phase_segments(ids)
        names = [name for name, _, _ in segments]
        assert names == list(task.phase_order), f"{task.name}: {names}"
        assert min(end - start for _, start, end in segments) >= MIN_SEGMENT
        soft = soft_skill_labels(ids, horizon=10, num_classes=len(SKILLS))
        np.testing.assert_allclose(soft.sum(-1), 1.0, atol=1e-6)
    item = FrameDataset(dataset, horizon=10, num_skills=len(SKILLS))[0]
    assert item["images"].shape == (3, 3, IMAGE_SIZE, IMAGE_SIZE)
    assert item["image_masks"].tolist() == [True, True, False]  # the third camera slot is padded out
    assert item["skill_soft"].sum() == pytest.approx(1.0)


def _project(renderer, data, camera, point):
    """Pixel (row, col) and optical-axis depth of a world point in `camera`'s render."""
    renderer.update_scene(data, camera=camera)
    cam = renderer.scene.camera[0]
    forward, up = np.array(cam.forward), np.array(cam.up)
    right = np.cross(forward, up)
    eye = (np.array(cam.pos) + np.array(renderer.scene.camera[1].pos)) / 2  # the two stereo eyes' midpoint
    v = point - eye
    z = v @ forward
    x, y = (v @ right) / z * cam.frustum_near, (v @ up) / z * cam.frustum_near
    half = cam.frustum_top  # square images: mjr_render sets the frustum's half-width to its half-height
    left, width = cam.frustum_center - half, 2 * half
    col = (x - left) / width * IMAGE_SIZE
    row = (cam.frustum_top - y) / (cam.frustum_top - cam.frustum_bottom) * IMAGE_SIZE
    return int(row), int(col), z


def test_masks_cover_the_target_wherever_it_is_visible():
    """Each role mask holds the pixel its body's centre projects to, in every frame whose depth shows that
    body there (not hidden behind the arm); stage selection picks the role the step's skill looks at."""
    with SuiteEnv("pick-place", NONE) as env:
        tracer = BranchTracer(make_expert(env.task))
        frame, checked = env.reset(7), {"object": 0, "destination": 0}
        bodies = {"object": env.data.body("obj"), "destination": env.data.body("goal_marker")}
        for _ in range(60):
            for role, body in bodies.items():
                row, col, z = _project(env.renderer, env.data, env.front, body.xpos.copy())
                if 0 <= row < IMAGE_SIZE and 0 <= col < IMAGE_SIZE and abs(frame.depth[row, col] - z) < 0.03:
                    patch = frame.masks["front"][role][max(0, row - 1) : row + 2, max(0, col - 1) : col + 2]
                    assert patch.any(), f"{role} visible at ({row},{col}) but not in its mask"
                    checked[role] += 1
            action, _ = tracer.act(env.expert_obs())
            frame, success = env.step(action)
            if success:
                break
    assert checked["object"] > 10 and checked["destination"] > 10
    assert SKILL_ROLE["reach"] == "object" and SKILL_ROLE["transport"] == "destination"


def test_grounding_tasks_name_the_target_colour_among_look_alike_pucks():
    """In pick-place the target puck and two look-alikes share a shape; only the instruction's colour tells them
    apart, and the object mask holds the target alone."""
    with SuiteEnv("pick-place", NONE) as env:
        colours = set()
        for seed in range(4):
            frame = env.reset(seed)
            colour = next(c for c in PUCK_COLOURS if f" {c} " in env.instruction)
            colours.add(colour)
            target = env.model.geom_rgba[env._obj_geoms[0], :3]
            lookalikes = [tuple(env.model.geom_rgba[g, :3]) for g in env._lookalike_geoms]
            assert np.allclose(target, PUCK_COLOURS[colour])
            assert sorted(lookalikes) == sorted(v for c, v in PUCK_COLOURS.items() if c != colour)
            pixels = frame.rgb["front"][frame.masks["front"]["object"] > 0].astype(float)
            assert len(pixels) > 5
            dominant = int(np.argmax(PUCK_COLOURS[colour]))
            assert (pixels.argmax(-1) == dominant).mean() > 0.8  # the masked pixels are the target's colour
    assert len(colours) > 1  # the target's colour varies with the seed


def _outputs(env: SuiteEnv, seed: int) -> dict:
    frame = env.reset(seed)
    out = {f"rgb.{c}": frame.rgb[c] for c in CAMERAS}
    out["depth"] = frame.depth
    out.update(
        {f"mask.{c}": np.stack([frame.masks[c][r] for r in ("object", "destination")]) for c in CAMERAS}
    )
    out["state"] = frame.state
    out["instruction"] = env.instruction
    return out


def _differs(a, b) -> bool:
    if isinstance(a, str):
        return a != b
    if a.dtype.kind == "f":
        return not np.allclose(a, b, atol=1e-6)
    return not np.array_equal(a, b)


def test_a_perturbed_reset_differs_from_the_plain_one_only_where_its_knob_says():
    seed = 5
    with SuiteEnv("pick-place", NONE) as env:
        plain = _outputs(env, seed)
        assert not any(_differs(v, plain[k]) for k, v in _outputs(env, seed).items())  # same seed, same scene
        for knob in KNOBS:
            condition = Perturbation(((knob, 2),))
            if knob == "distractors":
                with SuiteEnv("pick-place", condition) as other:
                    perturbed = _outputs(other, seed)
            else:
                env.set_perturbation(condition)
                perturbed = _outputs(env, seed)
            changed = {k for k in plain if _differs(perturbed[k], plain[k])}
            assert changed, f"{knob}:2 changed nothing"
            assert changed <= KNOB_TOUCHES[knob], f"{knob}:2 also changed {changed - KNOB_TOUCHES[knob]}"
        env.set_perturbation(NONE)  # an env reused across conditions restores everything a knob touched
        assert not any(_differs(v, plain[k]) for k, v in _outputs(env, seed).items())


def test_conditions_parse_with_levels_and_bare_knobs():
    assert Perturbation.parse("lighting:2+camera:1").name == "camera:1+lighting:2"
    assert [c.name for c in parse_conditions("lighting", all_levels_for_bare=True)] == [
        "lighting:1",
        "lighting:2",
        "lighting:3",
    ]
    with pytest.raises(UserError, match="unknown"):
        Perturbation.parse("fog:1")
    with pytest.raises(UserError, match="levels run from 1 to 3"):
        Perturbation.parse("camera:7")


def test_preview_writes_one_grid_per_knob_whose_rows_differ_as_intended(tmp_path):
    from PIL import Image

    assert main(["sim", "preview", "--out", str(tmp_path), "--seeds", "3"]) == 0
    tile_rows = IMAGE_SIZE  # each grid row: the views, then a caption strip
    for knob in KNOBS:
        grid = np.asarray(Image.open(tmp_path / f"{knob}.png"))
        rows = np.split(grid, 4, axis=0)
        images, captions = [r[:tile_rows] for r in rows], [r[tile_rows:] for r in rows]
        for level in (1, 2, 3):
            if knob == "language":
                assert np.array_equal(images[level], images[0]) and not np.array_equal(
                    captions[level], captions[0]
                )
            else:
                assert not np.array_equal(images[level], images[0]), (
                    f"{knob}:{level} looks like the plain scene"
                )
        if knob == "camera":  # only the front view moves; the wrist view stays
            assert np.array_equal(images[2][:, IMAGE_SIZE:], images[0][:, IMAGE_SIZE:])


def test_collection_resumes_after_an_interrupt_without_half_written_episodes(tmp_path, dataset, monkeypatch):
    """Interrupted while writing its second episode's videos, a collection leaves one whole episode; the rerun
    keeps it, writes the rest, and ends with the same episodes as an uninterrupted run with 2 workers."""
    from guidedvla.data.lerobot import writer as lerobot_writer

    task = resolve_tasks(tasks="button-press-topdown")
    encode, calls = lerobot_writer._encode_video, {"n": 0}

    def interrupted(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 3:  # episode 2, first camera: its data parquet is already on disk
            raise KeyboardInterrupt
        return encode(*args, **kwargs)

    monkeypatch.setattr(lerobot_writer, "_encode_video", interrupted)
    with pytest.raises(KeyboardInterrupt):
        collect(task, 2, tmp_path / "ds", workers=1, progress=False)
    assert LeRobotV3Dataset(tmp_path / "ds").num_episodes == 1
    monkeypatch.setattr(lerobot_writer, "_encode_video", encode)

    report = collect(task, 2, tmp_path / "ds", workers=1, progress=False)
    assert (report.skipped, report.written) == (1, 1)
    resumed, reference = LeRobotV3Dataset(tmp_path / "ds"), LeRobotV3Dataset(dataset)
    assert resumed.num_episodes == 2
    assert sorted(p.name for p in (tmp_path / "ds" / "data").rglob("*.parquet")) == [
        "file-000.parquet",
        "file-001.parquet",
    ]
    for e in range(2):
        assert resumed.episode(e)["seed"] == e
        np.testing.assert_array_equal(
            resumed.read_episode(e, ["action"])["action"], reference.read_episode(2 + e, ["action"])["action"]
        )


def test_failed_expert_episodes_are_dropped_and_counted(tmp_path):
    """With a 5-step horizon no expert succeeds: every tried seed is dropped, counted, and none is written."""
    task = resolve_tasks(tasks="button-press-topdown")
    report = collect(task, 1, tmp_path / "ds", workers=1, max_steps=5, progress=False)
    assert report.written == 0 and report.failed == 1 * 3 + 5  # the cap: 3x the wanted episodes, plus 5
    assert report.short == {"button-press-topdown": 1}
    assert LeRobotV3Dataset(tmp_path / "ds").num_episodes == 0
