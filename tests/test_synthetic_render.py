"""Rendering geometry against closed forms: projected world points land where their texture feature is drawn."""
import dataclasses

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from hybrid_vio.conventions import make_transform
from hybrid_vio.synthetic import textures as tx
from hybrid_vio.synthetic.config import WorldConfig
from hybrid_vio.synthetic.render import Renderer, intrinsics_from_fov, scale_intrinsics
from hybrid_vio.sequence import CameraIntrinsics
from hybrid_vio.synthetic.world import FlatGround, PathGround, World, build_world, empty_rects, make_rects

# camera axes (x right, y down, z forward) in the z-up render frame, looking along +x
R_LEVEL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
CAM = intrinsics_from_fov(192, 64, 81.6)


def marker_world(x_m: float = 10.0, y_m: float = 0.0, z_m: float = 2.0) -> tuple[World, np.ndarray]:
    """A 4 m x 4 m wall at x = x_m facing -x, whose marker (a disk of radius 0.75 m in black and white quadrants)
    has its X-junction at (x_m, y_m, z_m)."""
    half = 2.0
    origin = np.array([x_m, y_m + half, z_m - half])
    rects = make_rects(origin, [0.0, -1.0, 0.0], [0.0, 0.0, 1.0], (4.0, 4.0), tx.MARKER, (-0.5, -0.5), 1.0)
    assert np.allclose(rects.normal[0], [-1.0, 0.0, 0.0])
    return World(rects, FlatGround(), texture_seed=5), np.array([x_m, y_m, z_m])


def project(T_world_cam: np.ndarray, X: np.ndarray, cam=CAM) -> np.ndarray:
    Xc = T_world_cam[:3, :3].T @ (X - T_world_cam[:3, 3])
    return np.array([cam.fx * Xc[0] / Xc[2] + cam.cx, cam.fy * Xc[1] / Xc[2] + cam.cy])


def find_corner(image: np.ndarray, guess: np.ndarray) -> np.ndarray:
    """Sub-pixel X-junction (u, v) near guess, by OpenCV's cornerSubPix (independent of the renderer)."""
    img = image.astype(np.float32)
    pts = np.array([[guess]], np.float32)
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 100, 1e-4)
    return cv2.cornerSubPix(img, pts, (4, 4), (-1, -1), criteria)[0, 0].astype(float)


@pytest.mark.parametrize("seed", range(6))
def test_marker_point_projects_within_a_pixel_of_where_its_corner_is_drawn(seed):
    rng = np.random.default_rng(seed)
    world, centre = marker_world()
    renderer = Renderer(world, CAM, light="overcast")
    # camera 5-8 m in front of the wall, turned and tilted up to 12 deg about each axis, with the marker inside the
    # image
    while True:
        R = R_LEVEL @ Rotation.from_euler("xyz", rng.uniform(-12, 12, 3), degrees=True).as_matrix()
        o = np.array([rng.uniform(2.0, 5.0), rng.uniform(-0.8, 0.8), rng.uniform(1.2, 2.5)])
        T = make_transform(R, o)
        expected = project(T, centre)
        radius_px = CAM.fx * 0.75 / (centre[0] - o[0]) * 1.3
        if (radius_px + 1 < expected[0] < CAM.width - radius_px - 1
                and radius_px + 1 < expected[1] < CAM.height - radius_px - 1):
            break
    buffers = renderer.render_buffers(T)
    assert (buffers.surface == 0).sum() > 200, "the marker wall must fill part of the image"
    # start the corner search up to 1.5 px away from the answer, so that the answer is found, not given
    found = find_corner(buffers.radiance, expected + rng.uniform(-1.5, 1.5, 2))
    assert np.linalg.norm(found - expected) < 1.0, (found, expected)


def test_depth_of_the_ground_matches_the_closed_form_for_a_level_camera():
    h = 1.65
    renderer = Renderer(World(empty_rects(), FlatGround(), 1), CAM)
    buffers = renderer.render_buffers(make_transform(R_LEVEL, [3.0, -2.0, h]))
    v = np.arange(CAM.height)[:, None] * np.ones((1, CAM.width))
    below = v > CAM.cy + 2.0  # rows clearly below the horizon
    expected = h * CAM.fy / (v - CAM.cy)
    assert np.all(buffers.surface[below] == -1)
    assert np.allclose(buffers.depth_m[below], expected[below], rtol=1e-5)
    assert np.all(buffers.surface[v < CAM.cy] == -2)  # above the horizon: sky


def test_wet_ground_mirrors_the_marker_about_the_ground_plane():
    world, centre = marker_world(x_m=14.0, z_m=0.9)
    T = make_transform(R_LEVEL, [0.0, 0.0, 1.5])
    wet = Renderer(world, CAM, light="overcast", wet=True, wet_reflectivity=1.0)
    wet._puddles = np.ones_like(wet._puddles)  # uniform water: the reflection weight no longer varies in space
    # the same wall with its texture shifted by half a tile: mid grey where the marker was
    moved_world = World(dataclasses.replace(world.rects, tex_offset=world.rects.tex_offset + 256.0), FlatGround(), 5)
    moved = Renderer(moved_world, CAM, light="overcast", wet=True, wet_reflectivity=1.0)
    moved._puddles = wet._puddles
    a, b = wet.render_buffers(T), moved.render_buffers(T)
    ground = a.surface == -1
    diff = np.where(ground, a.radiance - b.radiance, 0.0)  # the mirror image of the marker, on the ground only
    assert np.abs(diff).max() > 0.05
    mirrored = centre * np.array([1.0, 1.0, -1.0])
    expected = project(T, mirrored)
    assert ground[int(round(expected[1])), int(round(expected[0]))]
    found = find_corner(diff, expected + np.array([1.2, -0.8]))
    assert np.linalg.norm(found - expected) < 1.0, (found, expected)


def test_scaled_intrinsics_keep_pixel_centres():
    full = CameraIntrinsics(718.856, 718.856, 607.1928, 185.2157, 1241, 376)
    small = scale_intrinsics(full, 192, 64)
    # a point at full-resolution pixel (u, v) lies at ((u + 0.5) s - 0.5) in the small image
    X = np.array([3.0, -1.0, 20.0])
    u_full = full.fx * X[0] / X[2] + full.cx
    u_small = small.fx * X[0] / X[2] + small.cx
    assert u_small == pytest.approx((u_full + 0.5) * 192 / 1241 - 0.5)


def test_world_keeps_clear_of_the_path_and_is_deterministic():
    t = np.linspace(0, 2 * np.pi, 400)
    path = np.stack([80 * np.cos(t), 50 * np.sin(t), np.zeros_like(t)], axis=1)  # a closed loop
    cfg = WorldConfig()
    w1 = build_world(path, cfg, np.random.default_rng(3))
    w2 = build_world(path, cfg, np.random.default_rng(3))
    assert len(w1.rects) > 100 and np.array_equal(w1.rects.origin, w2.rects.origin)
    solid = ~w1.rects.decal
    # every corner of every solid rectangle keeps the clearance to the dense path
    dense = np.stack([80 * np.cos(np.linspace(0, 2 * np.pi, 20000)), 50 * np.sin(np.linspace(0, 2 * np.pi, 20000))], 1)
    r = w1.rects
    corners = np.concatenate([r.origin, r.origin + r.e1 * r.size[:, :1], r.origin + r.e2 * r.size[:, 1:],
                              r.origin + r.e1 * r.size[:, :1] + r.e2 * r.size[:, 1:]])[np.tile(solid, 4), :2]
    d = np.min(np.linalg.norm(corners[:, None, :] - dense[None, ::10, :], axis=2), axis=1)
    assert d.min() > cfg.clearance_m - 0.1


def test_path_ground_follows_a_slope():
    s = np.arange(0.0, 200.0, 1.0)
    road = np.stack([s, np.zeros_like(s), 0.05 * s], axis=1)  # a 5 % climb along x
    g = PathGround(road)
    n, d = g.plane(np.array([100.0, 0.3, 6.6]))
    expected = np.array([-0.05, 0.0, 1.0]) / np.sqrt(1 + 0.05**2)
    assert np.allclose(n, expected, atol=1e-3)
    assert n @ np.array([100.0, 0.0, 5.0]) == pytest.approx(d, abs=0.05)


def test_box_faces_point_outwards_and_close_the_box():
    from hybrid_vio.synthetic.world import box_rects
    r = box_rects(np.array([3.0, -2.0]), 0.7, (2.0, 1.0), 0.5, 3.5, tx.OBJECT, 1.0, np.random.default_rng(0))
    centre = np.array([3.0, -2.0, 2.0])
    assert len(r) == 5
    assert np.allclose(np.cross(r.e1, r.e2), r.normal)
    face_centres = r.centers
    assert np.all(((face_centres - centre) * r.normal).sum(1) > 0)
    # opposite faces are 4 m and 2 m apart (the box is 4 x 2 x 3 m), the top is 3 m above the base
    d = np.abs(((face_centres - centre) * r.normal).sum(1))
    assert np.allclose(sorted(d), [1.0, 1.0, 1.5, 2.0, 2.0])
    assert np.allclose(sorted(r.size.prod(1)), [2 * 3, 2 * 3, 4 * 2, 4 * 3, 4 * 3])


def test_texture_lookups_at_more_points_than_opencv_takes_in_one_row():
    """A 640 x 480 frame's sky holds over 32,767 pixels, more than one row of cv2.remap may: the lookup goes in
    rows, and agrees with scipy's bilinear interpolation (cv2 rounds the weights to 1/32)."""
    from scipy.ndimage import map_coordinates
    from hybrid_vio.synthetic.render import _remap_points
    rng = np.random.default_rng(0)
    image = rng.random((64, 128)).astype(np.float32)
    mu = rng.uniform(0.0, 127.0, 70_001).astype(np.float32)
    mv = rng.uniform(0.0, 63.0, 70_001).astype(np.float32)
    got = _remap_points(image, mu, mv)
    want = map_coordinates(image, [mv, mu], order=1, mode="grid-wrap")
    assert got.shape == (70_001,)
    assert np.abs(got - want).max() < 0.04 and np.median(np.abs(got - want)) < 0.01


def test_a_renderer_refuses_a_camera_with_distortion():
    cam = CameraIntrinsics(50.0, 50.0, 31.5, 15.5, 64, 32, (0.1, 0.01, 0.0, 0.0), "radial-tangential")
    with pytest.raises(ValueError, match="pinhole camera; this one has radial-tangential distortion"):
        Renderer(build_world(np.zeros((2, 3)), WorldConfig(), np.random.default_rng(0)), cam)
