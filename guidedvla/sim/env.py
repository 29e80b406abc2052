"""One suite task as an environment that renders what the model sees and what the annotations need.

`SuiteEnv(task, perturbation).reset(seed)` builds the episode's scene (layout, look-alikes, clutter, camera,
lights, textures, instruction) from the seed and the condition; `step(action)` advances Meta-World by one
control step. Each returns a `Frame`: RGB per camera, depth in metres for the front camera, the two role masks
per camera (object / destination; `annotate.py` picks one per step from the skill), the 4-dim proprio state.

Rendering follows `notes/simulation.md`: EGL on llvmpipe, shadows, reflections and MSAA off, every site hidden.
The front camera is a free camera the project defines (upright by construction); the wrist camera is Meta-World's
`gripperPOV`, attached to the hand.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault(
    "LP_NUM_THREADS", "0"
)  # llvmpipe rasterises in the calling thread (notes/simulation.md)

import dataclasses
import warnings

import gymnasium
import mujoco
import numpy as np

from guidedvla.sim import perturb
from guidedvla.sim.perturb import NONE, Perturbation, knob_rng
from guidedvla.sim.tasks import N_TRAIN_PARAPHRASES, PUCK_COLOURS, TASKS, TaskSpec

IMAGE_SIZE = 112  # tiny model: patch 14 -> 8x8 patches per view, no resize
CAMERAS: tuple[str, ...] = ("front", "wrist")
STATE_DIM = 4  # hand xyz + gripper opening; never object positions
FPS = 80  # Meta-World control rate: timestep 2.5 ms x frame_skip 5

# front camera: (lookat, distance m, azimuth deg, elevation deg); MuJoCo free-camera convention
FRONT_VIEW = ((0.0, 0.7, 0.05), 0.75, 150.0, -40.0)
WRIST_CAMERA = "gripperPOV"
TABLE_BOUNDS = ((-0.28, 0.28), (0.42, 0.9))  # x, y where objects may be placed

LAYOUT_DRAWS = 8  # layouts tried per reset under the layout knob before taking the last
DEPTH_RANGE_M = 10.0  # farther than this (the sky) reads 0: no return, as a depth sensor reports it
GOAL_RGBA = (0.95, 0.8, 0.1, 1.0)  # yellow: no puck has that colour
CLUTTER_TYPES = (mujoco.mjtGeom.mjGEOM_BOX, mujoco.mjtGeom.mjGEOM_SPHERE, mujoco.mjtGeom.mjGEOM_CYLINDER)


@dataclasses.dataclass
class Frame:
    """Everything observed at one control step. Masks: [role] -> uint8 {0,1} [H, W] per camera."""

    rgb: dict[str, np.ndarray]  # camera -> uint8 [H, W, 3]
    depth: np.ndarray | None  # float32 [H, W] metres, front camera
    masks: dict[str, dict[str, np.ndarray]] | None  # camera -> role -> uint8 [H, W]
    state: np.ndarray  # float32 [4]


def _clutter_count(level: int) -> int:
    return 2 * level


def _spec_edits(task: TaskSpec, n_clutter: int):
    """An `_initialize_simulation` that adds the suite's bodies to the task's MJCF through MjSpec: a visible goal
    marker where the destination is only a site, look-alike pucks, clutter. All appended at the end of
    worldbody, so Meta-World's hard-coded qpos indices stay valid (notes/simulation.md 2.5)."""

    def initialize(env):
        spec = mujoco.MjSpec.from_file(env.fullpath)
        if task.goal_marker:
            marker = spec.worldbody.add_body(name="goal_marker", pos=[0, 0, -1])
            disc = task.goal_marker == "disc"
            marker.add_geom(
                name="goal_marker_geom",
                type=mujoco.mjtGeom.mjGEOM_CYLINDER if disc else mujoco.mjtGeom.mjGEOM_SPHERE,
                size=[0.035, 0.002, 0] if disc else [0.02, 0, 0],
                rgba=GOAL_RGBA,
                contype=0,
                conaffinity=0,
            )
        bodies = [("lookalike", i, mujoco.mjtGeom.mjGEOM_CYLINDER) for i in range(task.lookalikes)]
        bodies += [("clutter", i, CLUTTER_TYPES[i % len(CLUTTER_TYPES)]) for i in range(n_clutter)]
        for k, (kind, i, gtype) in enumerate(bodies):
            body = spec.worldbody.add_body(name=f"{kind}{i}", pos=[0.6 + 0.1 * k, 0.0, 0.02])
            body.add_freejoint()
            body.mass, body.inertia, body.explicitinertial = 0.1, [2e-5, 2e-5, 2e-5], True
            size = [0.02, 0.02, 0] if kind == "lookalike" else [0.018, 0.018, 0.018]
            body.add_geom(name=f"{kind}{i}_geom", type=gtype, size=size, rgba=[0.5, 0.5, 0.5, 1])
        spec.visual.global_.offwidth = max(spec.visual.global_.offwidth, IMAGE_SIZE)
        spec.visual.global_.offheight = max(spec.visual.global_.offheight, IMAGE_SIZE)
        spec.visual.quality.offsamples = 0  # no MSAA; must be set before the Renderer exists
        model = spec.compile()
        return model, mujoco.MjData(model)

    return initialize


def _make_metaworld_env(task: TaskSpec, n_clutter: int):
    """The goal-observable Meta-World env with the suite's bodies. The generated `*-goal-observable` class cannot
    be subclassed, so its init steps are repeated here (notes/simulation.md 2.5)."""
    from metaworld.env_dict import ENV_CLS_MAP

    base = ENV_CLS_MAP[task.env]
    cls = type(f"Suite{base.__name__}", (base,), {"_initialize_simulation": _spec_edits(task, n_clutter)})
    env = cls()
    env._partially_observable = False
    env._freeze_rand_vec = False
    env.seeded_rand_vec = True  # layouts drawn from env.np_random, which reset() seeds per episode
    del env.sawyer_observation_space
    env._set_task_called = True
    env.max_path_length = 10_000  # the suite enforces its own horizon per task
    return env


def _subtree(model: mujoco.MjModel, roots: list[int]) -> set[int]:
    keep = set(roots)
    for b in range(model.nbody):  # bodies are stored parents first
        if model.body_parentid[b] in keep and b != 0:
            keep.add(b)
    return keep


class SuiteEnv:
    """A suite task under one perturbation condition. Structural parts of the condition (how many clutter
    objects) are built into the model here; everything else is drawn at `reset(seed)`."""

    def __init__(
        self,
        task: str | TaskSpec,
        perturbation: Perturbation = NONE,
        *,
        render: bool = True,
        annotations: bool = True,
    ):
        self.task = TASKS[task] if isinstance(task, str) else task
        self.perturbation = perturbation
        self.annotations = annotations  # depth and masks; a policy in closed loop sees only RGB + state
        self.n_clutter = _clutter_count(perturbation.level("distractors"))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            self.env = _make_metaworld_env(self.task, self.n_clutter)
        self.model, self.data = self.env.model, self.env.data
        m = self.model
        self._orig = {
            "light_diffuse": m.light_diffuse.copy(),
            "light_dir": m.light_dir.copy(),
            "head_diffuse": m.vis.headlight.diffuse.copy(),
            "head_ambient": m.vis.headlight.ambient.copy(),
            "mat_rgba": m.mat_rgba.copy(),
            "hand_init_pos": np.array(self.env.hand_init_pos, dtype=np.float64),
            "reset_space": self.env._random_reset_space,
        }
        self._textures = {
            name: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_TEXTURE, name)
            for name in ("T_table", "T_floor", "T_wallmetal")
        }
        self._tex_orig = {t: self._tex_view(t).copy() for t in self._textures.values() if t >= 0}
        self._tex_dirty: set[int] = set()
        self._role_luts = self._build_role_luts()
        self._lookalike_geoms = [m.geom(f"lookalike{i}_geom").id for i in range(self.task.lookalikes)]
        self._clutter_geoms = [m.geom(f"clutter{i}_geom").id for i in range(self.n_clutter)]
        self._obj_geoms = [g for g in range(m.ngeom) if m.geom_bodyid[g] == self._body("obj")]
        self._orig["geom_rgba"] = m.geom_rgba.copy()
        self._orig["geom_matid"] = m.geom_matid.copy()
        self.renderer = None
        if render:
            self.renderer = mujoco.Renderer(m, IMAGE_SIZE, IMAGE_SIZE)
            self.renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
            self.renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        self._scene_option = mujoco.MjvOption()
        self._scene_option.sitegroup[:] = 0  # sites (goal, end-effector markers) never show
        self.front = mujoco.MjvCamera()
        self.front.type = mujoco.mjtCamera.mjCAMERA_FREE
        self._wrist = m.camera(WRIST_CAMERA).id
        self.obs: np.ndarray | None = None
        self.instruction = ""
        self.seed: int | None = None
        self._noise_rng: np.random.Generator | None = None

    def serves(self, task: str, perturbation: Perturbation) -> bool:
        """Whether this env's model fits (task, perturbation), so `set_perturbation` can stand in for a rebuild."""
        return self.task.name == task and _clutter_count(perturbation.level("distractors")) == self.n_clutter

    def set_perturbation(self, perturbation: Perturbation) -> None:
        """Switch condition for the next reset; one that needs another number of clutter bodies needs a new env."""
        if not self.serves(self.task.name, perturbation):
            raise ValueError(f"{perturbation.name} needs another model; build a new SuiteEnv for it")
        self.perturbation = perturbation

    # --- model lookups ---

    def _body(self, name: str) -> int:
        return mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, name)

    def _tex_view(self, tex_id: int) -> np.ndarray:
        m = self.model
        adr, n = m.tex_adr[tex_id], m.tex_width[tex_id] * m.tex_height[tex_id] * m.tex_nchannel[tex_id]
        return m.tex_data[adr : adr + n]

    def _build_role_luts(self) -> dict[str, np.ndarray]:
        """Role -> bool [ngeom + 1]: which geoms' pixels belong to that role's mask (last entry: background)."""
        m = self.model
        luts = {}
        for role, names in self.task.roles.items():
            ids = [self._body(n) for n in names]
            if min(ids) < 0:
                raise ValueError(
                    f"{self.task.name}: role {role} names a body missing from the model: {names}"
                )
            bodies = _subtree(m, ids)
            luts[role] = np.append(np.isin(m.geom_bodyid, sorted(bodies)), False)
        return luts

    # --- episode ---

    def reset(self, seed: int) -> Frame:
        """The plain scene of `seed`, then the condition's knobs, each from its own random stream."""
        self.seed = int(seed)
        p = self.perturbation
        if p.level("layout"):
            # A wider range can put objects or goals out of the hand's reach; draw layouts from the knob's
            # stream until the scripted expert solves one, so the knob changes the scene, not the task.
            draws = knob_rng(seed, "layout").integers(2**31, size=LAYOUT_DRAWS)
            for layout_seed in draws:
                self._build_scene(seed, int(layout_seed))
                if self._expert_solves():
                    break
            colour, scene_rng = self._build_scene(seed, int(layout_seed))
        else:
            colour, scene_rng = self._build_scene(seed, self.seed)

        train = self.task.instructions[:N_TRAIN_PARAPHRASES]
        text = train[int(scene_rng.integers(len(train)))]
        if p.level("language"):
            held_out = self.task.instructions[N_TRAIN_PARAPHRASES:]
            text = perturb.paraphrase(knob_rng(seed, "language"), p.level("language"), held_out)
        self.instruction = text.format(colour=colour) if self.task.lookalikes else text

        self._set_camera(p.level("camera"), knob_rng(seed, "camera"))
        self._set_lighting(p.level("lighting"), knob_rng(seed, "lighting"))
        self._set_textures(p.level("texture"), knob_rng(seed, "texture"))
        self._noise_rng = knob_rng(seed, "noise")
        return self.observe()

    def _build_scene(self, seed: int, layout_seed: int) -> tuple[str, np.random.Generator]:
        """Meta-World's reset (object and goal placement drawn from `layout_seed`), then the suite's bodies.
        Returns the target colour and the scene stream, positioned for the instruction draw."""
        p, env = self.perturbation, self.env
        scene_rng = knob_rng(seed, "scene")
        env._random_reset_space = self._layout_space(p.level("layout"))
        hand = self._orig["hand_init_pos"].copy()
        if p.level("robot_init"):
            hand = hand + perturb.hand_offset(knob_rng(seed, "robot_init"), p.level("robot_init"))
            hand = np.clip(hand, env.mocap_low + 0.02, env.mocap_high - 0.02)
        env.hand_init_pos = hand
        env.seed(layout_seed)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            env.reset()
        self._place_goal_marker()
        colour = self._place_lookalikes(scene_rng, p.level("layout"))
        self._place_clutter(knob_rng(seed, "distractors"))
        mujoco.mj_forward(self.model, self.data)
        self.obs = env._get_obs()
        env._prev_obs = self.obs[:18].copy()
        self.obs[18:36] = env._prev_obs
        return colour, scene_rng

    def _expert_solves(self) -> bool:
        """Run the scripted expert from the current state, without rendering (this consumes the episode)."""
        from guidedvla.sim.expert import make_expert

        expert = make_expert(self.task)
        for _ in range(self.task.max_steps):
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                _, success = self.step(expert.get_action(self.obs), observe=False)
            if success:
                return True
        return False

    def step(self, action: np.ndarray, *, observe: bool = True) -> tuple[Frame | None, bool]:
        """One control step; returns the next frame (None with `observe=False`) and whether the task is solved."""
        action = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            obs, _, _, _, info = self.env.step(action)
        self.obs = obs
        return (self.observe() if observe else None), bool(info["success"])

    @property
    def state(self) -> np.ndarray:
        return self.obs[:STATE_DIM].astype(np.float32)

    def observe(self) -> Frame:
        """Render the current scene: only the state when built with render=False, only RGB and state when built
        with annotations=False."""
        if self.renderer is None:
            return Frame(rgb={}, depth=None, masks=None, state=self.state)
        r, d, opt = self.renderer, self.data, self._scene_option
        cams = {"front": self.front, "wrist": self._wrist}
        rgb = {}
        for name, cam in cams.items():
            r.update_scene(d, camera=cam, scene_option=opt)
            rgb[name] = r.render().copy()
        noise = self.perturbation.level("noise")
        if noise:
            rgb = {k: perturb.rgb_noise(self._noise_rng, noise, v) for k, v in rgb.items()}
        if not self.annotations:
            return Frame(rgb=rgb, depth=None, masks=None, state=self.state)
        r.enable_depth_rendering()
        r.update_scene(d, camera=self.front, scene_option=opt)
        depth = r.render().astype(np.float32)
        r.disable_depth_rendering()
        no_return = depth > DEPTH_RANGE_M
        if noise:
            depth = perturb.depth_noise(self._noise_rng, noise, depth)
        depth[no_return] = 0.0
        role_masks = {}
        r.enable_segmentation_rendering()
        for name, cam in cams.items():
            r.update_scene(d, camera=cam, scene_option=opt)
            seg = r.render()
            geom = np.where(seg[..., 1] == mujoco.mjtObj.mjOBJ_GEOM, seg[..., 0], -1)  # -1 -> lut's False
            role_masks[name] = {role: lut[geom].astype(np.uint8) for role, lut in self._role_luts.items()}
        r.disable_segmentation_rendering()
        return Frame(rgb=rgb, depth=depth, masks=role_masks, state=self.state)

    def expert_obs(self) -> np.ndarray:
        """Meta-World's full state observation (object and goal positions): for the scripted expert only."""
        return self.obs

    def close(self) -> None:
        if self.renderer is not None:
            self.renderer.close()
            self.renderer = None
        self.env.close()

    def __enter__(self) -> SuiteEnv:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # --- knobs applied at reset ---

    def _layout_space(self, level: int) -> gymnasium.spaces.Box:
        space = self._orig["reset_space"]
        if not level:
            return space
        low, high = space.low.astype(np.float64).copy(), space.high.astype(np.float64).copy()
        for i in range(low.size):
            axis = i % 3
            if axis == 2 or high[i] - low[i] < 1e-6:
                continue  # heights and fixed coordinates stay as the task defines them
            centre, half = (low[i] + high[i]) / 2, (high[i] - low[i]) / 2 * (1 + 0.5 * level)
            lo, hi = TABLE_BOUNDS[axis]
            low[i], high[i] = max(centre - half, min(lo, low[i])), min(centre + half, max(hi, high[i]))
        return gymnasium.spaces.Box(low, high, dtype=np.float64)

    def _place_goal_marker(self) -> None:
        if self.task.goal_marker:
            target = np.array(self.env._target_pos, dtype=np.float64)
            if self.task.goal_marker == "disc":
                target[2] = 0.001
            self.model.body_pos[self._body("goal_marker")] = target

    def _free_qpos_adr(self, body: str) -> int:
        return self.model.jnt_qposadr[self.model.body_jntadr[self._body(body)]]

    def _occupied_xy(self) -> list[np.ndarray]:
        """Where things already stand: every task body, the goal and the hand."""
        m, d = self.model, self.data
        mocap = self._body("mocap")
        xy = [d.xpos[b, :2].copy() for b in range(mocap + 1, m.nbody) if m.body_parentid[b] == 0]
        xy = [p for p in xy if np.all(np.isfinite(p)) and abs(p[0]) < 1]
        if self.env._target_pos is not None:
            xy.append(np.asarray(self.env._target_pos)[:2])
        xy.append(self.env.tcp_center[:2].copy())
        return xy

    def _sample_free_xy(self, rng, box, occupied, min_dist) -> np.ndarray:
        for _ in range(200):
            xy = np.array([rng.uniform(*box[0]), rng.uniform(*box[1])])
            if all(np.linalg.norm(xy - o) >= min_dist for o in occupied):
                return xy
        return xy

    def _set_free_body(self, body: str, xy: np.ndarray, z: float) -> None:
        adr = self._free_qpos_adr(body)
        self.data.qpos[adr : adr + 7] = [xy[0], xy[1], z, 1, 0, 0, 0]
        dof = self.model.jnt_dofadr[self.model.body_jntadr[self._body(body)]]
        self.data.qvel[dof : dof + 6] = 0

    def _place_lookalikes(self, rng: np.random.Generator, layout_level: int) -> str:
        """Recolour the target puck and place same-shaped pucks of the other colours; returns the target colour."""
        m = self.model
        m.geom_rgba[:] = self._orig["geom_rgba"]
        m.geom_matid[:] = self._orig["geom_matid"]
        if not self.task.lookalikes:
            return ""
        names = list(PUCK_COLOURS)
        colour = names[int(rng.integers(len(names)))]
        for g in self._obj_geoms:
            m.geom_matid[g] = -1  # a material would override geom_rgba (MuJoCo rule)
            m.geom_rgba[g] = (*PUCK_COLOURS[colour], 1.0)
        others = [c for c in names if c != colour]
        spread = 0.12 * (1 + 0.5 * layout_level)
        occupied = self._occupied_xy()
        obj_xy = self.data.body("obj").xpos[:2]
        box = ((obj_xy[0] - spread, obj_xy[0] + spread), (max(0.5, obj_xy[1] - spread), obj_xy[1] + spread))
        for i, g in enumerate(self._lookalike_geoms):
            m.geom_rgba[g] = (*PUCK_COLOURS[others[i % len(others)]], 1.0)
            xy = self._sample_free_xy(rng, box, occupied, 0.07)
            occupied.append(xy)
            self._set_free_body(f"lookalike{i}", xy, 0.02)
        mujoco.mj_kinematics(m, self.data)  # body positions for the clutter placement that follows
        return colour

    def _place_clutter(self, rng: np.random.Generator) -> None:
        occupied = self._occupied_xy()
        for i, g in enumerate(self._clutter_geoms):
            self.model.geom_rgba[g] = (*rng.uniform(0.1, 0.95, size=3), 1.0)
            xy = self._sample_free_xy(rng, TABLE_BOUNDS, occupied, 0.09)
            occupied.append(xy)
            self._set_free_body(f"clutter{i}", xy, 0.02)

    def _set_camera(self, level: int, rng: np.random.Generator) -> None:
        lookat, distance, azimuth, elevation = FRONT_VIEW
        if level:
            d_az, d_el, scale = perturb.camera_offsets(rng, level)
            azimuth, elevation, distance = azimuth + d_az, elevation + d_el, distance * scale
        self.front.lookat[:] = lookat
        self.front.distance, self.front.azimuth, self.front.elevation = distance, azimuth, elevation

    def _set_lighting(self, level: int, rng: np.random.Generator) -> None:
        m, o = self.model, self._orig
        m.light_diffuse[:], m.light_dir[:] = o["light_diffuse"], o["light_dir"]
        m.vis.headlight.diffuse[:], m.vis.headlight.ambient[:] = o["head_diffuse"], o["head_ambient"]
        if not level:
            return
        scale, jitter, head = perturb.light_params(rng, level, m.nlight)
        m.light_diffuse[:] = np.clip(o["light_diffuse"] * scale, 0, 1)
        direction = o["light_dir"] + jitter
        m.light_dir[:] = direction / np.linalg.norm(direction, axis=1, keepdims=True)
        m.vis.headlight.diffuse[:] = np.clip(o["head_diffuse"] * head, 0, 1)
        m.vis.headlight.ambient[:] = np.clip(o["head_ambient"] * head, 0, 1)

    def _set_textures(self, level: int, rng: np.random.Generator) -> None:
        m = self.model
        m.mat_rgba[:] = self._orig["mat_rgba"]
        for tex in list(self._tex_dirty):
            self._tex_view(tex)[:] = self._tex_orig[tex]
            self._upload(tex)
        self._tex_dirty.clear()
        if not level:
            return
        table_mat = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_MATERIAL, "table_wood")
        if table_mat >= 0:
            m.mat_rgba[table_mat, :3] = rng.uniform(0.3, 1.0, size=3)
        if level >= 2:
            targets = ["T_table"] + (["T_floor", "T_wallmetal"] if level >= 3 else [])
            for name in targets:
                tex = self._textures[name]
                if tex < 0:
                    continue
                shape = (m.tex_height[tex], m.tex_width[tex], m.tex_nchannel[tex])
                self._tex_view(tex)[:] = perturb.texture_image(rng, level, shape).reshape(-1)
                self._tex_dirty.add(tex)
                self._upload(tex)

    def _upload(self, tex: int) -> None:
        if self.renderer is not None:
            mujoco.mjr_uploadTexture(self.model, self.renderer._mjr_context, tex)
