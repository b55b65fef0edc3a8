"""Camera: z-buffer visibility (hidden points absent) and the fixed-size partial cloud."""

import numpy as np

from doughlab.tasks.camera import Camera, partial_point_cloud, visible_mask
from doughlab.tasks.configs import train_configs
from doughlab.tasks.scene import dough_particles


def test_point_hidden_behind_another_is_absent():
    cam = Camera.oblique()
    front = np.array([0.3, 0.05, 0.3])
    ray = front - np.asarray(cam.eye)
    ray /= np.linalg.norm(ray)
    behind = front + 0.1 * ray  # same pixel, 0.1 deeper
    aside = front + np.array([0.15, 0.0, 0.0])
    vis = visible_mask(np.stack([front, behind, aside]), cam, spacing=0.01)
    assert vis.tolist() == [True, False, True]
    # alone, the far point is visible
    assert visible_mask(behind[None], cam, spacing=0.01).tolist() == [True]


def test_sphere_shows_only_its_camera_facing_side():
    cfg = train_configs()[62]
    x = dough_particles(cfg, 4000)
    cam = Camera.oblique()
    spacing = (cfg.volume / len(x)) ** (1 / 3)
    vis = visible_mask(x, cam, spacing)
    to_cam = np.asarray(cam.eye) - cfg.dough_center
    to_cam /= np.linalg.norm(to_cam)
    side = (x - cfg.dough_center) @ to_cam / cfg.radius  # +1 facing the camera, −1 away
    assert 0.05 < vis.mean() < 0.5
    assert side[vis].min() > -0.2  # nothing from the far side
    assert np.mean(side[vis] > 0.3) > 0.8
    # occluded interior: no visible point deep inside the sphere
    assert np.linalg.norm(x[vis] - cfg.dough_center, axis=1).min() > 0.6 * cfg.radius


def test_partial_cloud_fixed_size_and_seeded():
    cfg = train_configs()[3]
    x = dough_particles(cfg, 1000)
    cam = Camera.oblique()
    sp = (cfg.volume / len(x)) ** (1 / 3)
    a = partial_point_cloud(x, cam, 256, np.random.default_rng(5), sp)
    b = partial_point_cloud(x, cam, 256, np.random.default_rng(5), sp)
    c = partial_point_cloud(x, cam, 2000, np.random.default_rng(5), sp)  # more than visible: repeats
    assert a.shape == (256, 3) and a.dtype == np.float32 and c.shape == (2000, 3)
    np.testing.assert_array_equal(a, b)
    vis = set(map(tuple, x[visible_mask(x, cam, sp)].astype(np.float32)))
    assert set(map(tuple, a)) <= vis and set(map(tuple, c)) == vis
