"""3D lifting: depth to world points through the front camera, action chunks to hand trajectories."""

import numpy as np

from workbench import lift


def test_a_free_camera_looks_where_mujoco_renders_it():
    # forward / up as MuJoCo 3.3's renderer reported them (scene.camera[0]) for a free camera at az 150, el -35
    cam = lift.free_camera((0.0, 0.68, 0.06), 0.9, 150.0, -35.0, 112, 112)
    np.testing.assert_allclose(cam.forward, [-0.7094065, 0.40957603, -0.57357645], atol=1e-6)
    np.testing.assert_allclose(cam.up, [-0.49673176, 0.28678823, 0.81915206], atol=1e-6)
    np.testing.assert_allclose(cam.position + 0.9 * cam.forward, [0.0, 0.68, 0.06], atol=1e-9)
    assert abs(cam.focal - 56 / np.tan(np.radians(22.5))) < 1e-9


def test_the_front_camera_is_the_suites_front_view_unless_the_dataset_says_otherwise():
    from guidedvla.sim.env import FRONT_VIEW

    lookat, distance, _, _ = FRONT_VIEW
    cam = lift.front_camera(112, 112)
    np.testing.assert_allclose(cam.position + distance * cam.forward, lookat, atol=1e-9)
    custom = lift.front_camera(64, 64, {"camera.front": {"fovy": 60.0, "lookat": [0, 0, 0], "distance": 2.0}})
    np.testing.assert_allclose(np.linalg.norm(custom.position), 2.0)
    assert abs(custom.focal - 32 / np.tan(np.radians(30))) < 1e-9


def test_lifted_pixels_project_back_onto_their_own_centres():
    cam = lift.front_camera(40, 30)
    depth = np.random.default_rng(0).uniform(0.5, 2.0, (30, 40)).astype(np.float32)
    depth[3, 4] = 0  # no return: no point
    points, pixels = lift.unproject(depth, cam)
    assert len(points) == 30 * 40 - 1 and 3 * 40 + 4 not in pixels
    rc = cam.project(points)
    np.testing.assert_allclose(rc, np.stack([pixels // 40 + 0.5, pixels % 40 + 0.5], 1), atol=1e-3)


def test_a_camera_looking_down_lifts_constant_depth_onto_the_table_plane():
    cam = lift.free_camera((0.0, 0.0, 0.0), 1.0, 90.0, -90.0, 16, 16)
    points, _ = lift.unproject(np.ones((16, 16), np.float32), cam, stride=2)
    assert len(points) == 64
    np.testing.assert_allclose(points[:, 2], 0.0, atol=1e-6)


def test_the_frustum_rotation_maps_camera_z_onto_the_view_direction():
    cam = lift.front_camera(112, 112)
    w, x, y, z = cam.wxyz()
    R = np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )
    np.testing.assert_allclose(R, cam.rotation, atol=1e-6)
    np.testing.assert_allclose(R[:, 2], cam.forward, atol=1e-6)


def test_a_chunk_of_unit_actions_moves_the_hand_one_centimetre_per_step():
    path = lift.chunk_trajectory(np.array([0.1, 0.6, 0.2]), np.tile([1.0, 0.0, -1.0, 1.0], (5, 1)))
    np.testing.assert_allclose(path[-1], [0.15, 0.6, 0.15])
    assert path.shape == (6, 3)
