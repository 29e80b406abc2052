"""3D: the front camera's geometry, depth lifted to a world-frame point cloud, action chunks as trajectories.

The suite's datasets carry no camera metadata, so the front camera is rebuilt from the suite's definition
(`guidedvla.sim.env.FRONT_VIEW`, a MuJoCo free camera: lookat, distance, azimuth, elevation in degrees) and
MuJoCo's default vertical field of view (45 degrees): focal f = (H/2) / tan(fovy/2), principal point at the image
centre, square pixels. A dataset's `meta/info.json` may override this with `"camera.front": {"fovy", "lookat",
"distance", "azimuth", "elevation"}`. Episodes under the `camera` perturbation moved the camera; their clouds
are drawn from the nominal pose.

World axes are MuJoCo's (z up). Camera axes: forward f, up u, right r = f x u; pixel (row v, column u) at its
centre looks along f + ((u+0.5) - W/2)/f_px * r - ((v+0.5) - H/2)/f_px * u.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

DEFAULT_FOVY = 45.0  # MuJoCo `visual/global/fovy` default, used by free cameras
ACTION_SCALE = 0.01  # Meta-World SawyerXYZEnv.action_scale: a unit action moves the mocap 1 cm


@dataclasses.dataclass(frozen=True)
class PinholeCamera:
    width: int
    height: int
    fovy: float
    position: np.ndarray  # [3] world
    forward: np.ndarray  # [3] unit
    up: np.ndarray  # [3] unit

    @property
    def focal(self) -> float:
        return (self.height / 2) / math.tan(math.radians(self.fovy) / 2)

    @property
    def right(self) -> np.ndarray:
        return np.cross(self.forward, self.up)

    @property
    def intrinsics(self) -> np.ndarray:
        """3x3 K (pixel units; principal point at the image centre)."""
        f = self.focal
        return np.array([[f, 0, self.width / 2], [0, f, self.height / 2], [0, 0, 1]])

    @property
    def rotation(self) -> np.ndarray:
        """World-from-camera rotation in the OpenCV convention (x right, y down, z forward) as columns."""
        return np.stack([self.right, -self.up, self.forward], axis=1)

    def wxyz(self) -> np.ndarray:
        """The rotation as a (w, x, y, z) quaternion (viser's camera frustum convention is OpenCV's)."""
        return _quaternion(self.rotation)

    def project(self, points: np.ndarray) -> np.ndarray:
        """World points [..., 3] -> (row, column) pixel coordinates [..., 2] (continuous; centre of pixel 0 is 0.5)."""
        rel = np.asarray(points, np.float64) - self.position
        z = rel @ self.forward
        x, y = rel @ self.right, rel @ self.up
        f = self.focal
        return np.stack([self.height / 2 - f * y / z, self.width / 2 + f * x / z], -1)


def free_camera(
    lookat, distance: float, azimuth: float, elevation: float, width: int, height: int, fovy=DEFAULT_FOVY
) -> PinholeCamera:
    """A MuJoCo free camera (mjv_cameraInRoom): forward from azimuth/elevation, position lookat - d * forward."""
    az, el = math.radians(azimuth), math.radians(elevation)
    forward = np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
    up = np.array([-math.sin(el) * math.cos(az), -math.sin(el) * math.sin(az), math.cos(el)])
    position = np.asarray(lookat, np.float64) - distance * forward
    return PinholeCamera(width, height, float(fovy), position, forward, up)


def front_camera(width: int, height: int, info: dict | None = None) -> PinholeCamera:
    """The suite's front camera, or the one a dataset's info.json describes under "camera.front"."""
    from guidedvla.sim.env import FRONT_VIEW

    lookat, distance, azimuth, elevation = FRONT_VIEW
    meta = (info or {}).get("camera.front") or {}
    return free_camera(
        meta.get("lookat", lookat),
        float(meta.get("distance", distance)),
        float(meta.get("azimuth", azimuth)),
        float(meta.get("elevation", elevation)),
        width,
        height,
        float(meta.get("fovy", DEFAULT_FOVY)),
    )


def unproject(depth: np.ndarray, camera: PinholeCamera, stride: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Depth [H, W] (metres along the optical axis, 0 = no return) -> world points [N, 3] and the flat pixel
    indices [N] (row-major into [H, W]) they came from, so colours or lifted attention can be gathered per point.
    `stride` keeps every stride-th pixel in each direction."""
    H, W = depth.shape
    f = camera.focal
    rows, cols = np.arange(0, H, stride), np.arange(0, W, stride)
    v, u = np.meshgrid(rows + 0.5, cols + 0.5, indexing="ij")
    x = (u - W / 2) / f
    y = -(v - H / 2) / f
    rays = camera.forward + x[..., None] * camera.right + y[..., None] * camera.up  # unit depth along forward
    d = depth[np.ix_(rows, cols)]
    flat = (rows[:, None] * W + cols[None, :]).reshape(-1)
    valid = (d > 0).reshape(-1)
    points = (camera.position + d[..., None] * rays).reshape(-1, 3)
    return points[valid].astype(np.float32), flat[valid]


def chunk_trajectory(start: np.ndarray, actions: np.ndarray, scale: float = ACTION_SCALE) -> np.ndarray:
    """Hand positions [A+1, 3] reached by a chunk of Meta-World delta actions [A, >=3] from `start` [3]."""
    steps = np.asarray(actions, np.float64)[:, :3].clip(-1, 1) * scale
    return np.concatenate([np.asarray(start, np.float64)[None, :3], start[:3] + np.cumsum(steps, 0)])


def _quaternion(R: np.ndarray) -> np.ndarray:  # noqa: N803 (R is a rotation matrix)
    w = math.sqrt(max(0.0, 1 + R[0, 0] + R[1, 1] + R[2, 2])) / 2
    x = math.copysign(math.sqrt(max(0.0, 1 + R[0, 0] - R[1, 1] - R[2, 2])) / 2, R[2, 1] - R[1, 2])
    y = math.copysign(math.sqrt(max(0.0, 1 - R[0, 0] + R[1, 1] - R[2, 2])) / 2, R[0, 2] - R[2, 0])
    z = math.copysign(math.sqrt(max(0.0, 1 - R[0, 0] - R[1, 1] + R[2, 2])) / 2, R[1, 0] - R[0, 1])
    return np.array([w, x, y, z])
