"""The scene: a ground surface and textured rectangles (building faces, object faces, poles, lane-marking decals).

Render frame: z up. Every surface but the ground is a planar rectangle {O + a e1 + b e2 : 0 <= a <= L1,
0 <= b <= L2} with unit, orthogonal e1, e2 and outward normal n = e1 x e2 (only its front side is drawn). Boxes
(buildings, parked cars, crates, poles) are their five outward-facing rectangles (no bottom). Lane markings are
decals: rectangles lying on the ground, drawn only where the ground is what the pixel sees.

The world is built along a path (the horizontal track of the body), so that every frame sees texture: building rows
at a setback on both sides, objects and poles near the road, lane markings on it; nothing comes closer to the path
than the clearance. Ground: the plane z = 0 (`FlatGround`), or, along a real trajectory with hills, the local plane
of the smoothed road under the camera (`PathGround`).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import gaussian_filter1d
from scipy.spatial import cKDTree

from hybrid_vio.synthetic import textures as tx
from hybrid_vio.synthetic.config import WorldConfig


@dataclass(frozen=True)
class Rects:
    """K rectangles: origin, e1, e2, normal (K, 3); size (K, 2) metres along e1, e2; material (K,) int;
    tex_offset (K, 2) texels; albedo (K,); decal (K,) bool."""

    origin: np.ndarray
    e1: np.ndarray
    e2: np.ndarray
    normal: np.ndarray
    size: np.ndarray
    material: np.ndarray
    tex_offset: np.ndarray
    albedo: np.ndarray
    decal: np.ndarray

    def __len__(self) -> int:
        return len(self.origin)

    @property
    def centers(self) -> np.ndarray:
        return self.origin + 0.5 * (self.e1 * self.size[:, :1] + self.e2 * self.size[:, 1:])

    @property
    def radii(self) -> np.ndarray:
        return 0.5 * np.hypot(self.size[:, 0], self.size[:, 1])

    def mirrored(self, n: np.ndarray, d: float) -> "Rects":
        """The rectangles mirrored in the plane n.x = d (n unit).

        Origins, e1, e2 and the outward normal are mirrored; the mirror flips handedness (normal = -(e1 x e2) after
        it), which the renderer does not rely on: it uses `normal` for the plane and e1, e2 for the texture
        coordinates, so a mirrored face shows the mirror image of the same texture.
        """
        n = np.asarray(n, dtype=float)

        def vec(v):
            return v - 2.0 * (v @ n)[:, None] * n

        origin = self.origin - 2.0 * (self.origin @ n - d)[:, None] * n
        return Rects(origin, vec(self.e1), vec(self.e2), vec(self.normal), self.size, self.material,
                     self.tex_offset, self.albedo, self.decal)

    def subset(self, index) -> "Rects":
        return Rects(*(getattr(self, f)[index] for f in Rects.__dataclass_fields__))

    @staticmethod
    def concat(parts: list["Rects"]) -> "Rects":
        parts = [p for p in parts if len(p)]
        if not parts:
            return empty_rects()
        return Rects(*(np.concatenate([getattr(p, f) for p in parts]) for f in Rects.__dataclass_fields__))


def empty_rects() -> Rects:
    z3 = np.zeros((0, 3))
    return Rects(z3, z3, z3, z3, np.zeros((0, 2)), np.zeros(0, int), np.zeros((0, 2)), np.zeros(0), np.zeros(0, bool))


def make_rects(origin, e1, e2, size, material, tex_offset, albedo, decal=False) -> Rects:
    origin, e1, e2 = (np.atleast_2d(np.asarray(a, dtype=float)) for a in (origin, e1, e2))
    k = len(origin)
    e1 = e1 / np.linalg.norm(e1, axis=1, keepdims=True)
    e2 = e2 - (e2 * e1).sum(1, keepdims=True) * e1
    e2 = e2 / np.linalg.norm(e2, axis=1, keepdims=True)
    return Rects(origin, e1, e2, np.cross(e1, e2), np.broadcast_to(np.asarray(size, float), (k, 2)).copy(),
                 np.broadcast_to(np.asarray(material, int), (k,)).copy(),
                 np.broadcast_to(np.asarray(tex_offset, float), (k, 2)).copy(),
                 np.broadcast_to(np.asarray(albedo, float), (k,)).copy(), np.full(k, bool(decal)))


def box_rects(center_xy, yaw: float, half_xy, z0: float, z1: float, material: int, albedo: float,
              rng: np.random.Generator, top: bool = True) -> Rects:
    """The four sides (and the top) of an upright box, as outward-facing rectangles."""
    c, s = np.cos(yaw), np.sin(yaw)
    u, v, up = np.array([c, s, 0.0]), np.array([-s, c, 0.0]), np.array([0.0, 0.0, 1.0])
    hx, hy = half_xy
    base = np.array([center_xy[0], center_xy[1], z0])
    h = z1 - z0
    origins, e1s, e2s, sizes = [], [], [], []
    # each side: e1 along the face (counter-clockwise seen from above), e2 up, so e1 x e2 points outwards
    for normal, along, half_n, half_a in ((u, v, hx, hy), (v, -u, hy, hx), (-u, -v, hx, hy), (-v, u, hy, hx)):
        origins.append(base + normal * half_n - along * half_a)
        e1s.append(along)
        e2s.append(up)
        sizes.append((2 * half_a, h))
    if top:
        origins.append(base + up * h - u * hx - v * hy)
        e1s.append(u)
        e2s.append(v)
        sizes.append((2 * hx, 2 * hy))
    k = len(origins)
    return make_rects(origins, e1s, e2s, sizes, np.full(k, material), rng.uniform(0, tx.TILE, (k, 2)),
                      albedo * rng.uniform(0.85, 1.15, k))


# ---------------------------------------------------------------- ground models
class FlatGround:
    """The plane z = 0."""

    def plane(self, position: np.ndarray) -> tuple[np.ndarray, float]:
        """(n (3,), d) of the ground plane n.x = d seen from `position` (3,)."""
        return np.array([0.0, 0.0, 1.0]), 0.0

    def height(self, xy: np.ndarray) -> np.ndarray:
        return np.zeros(len(np.atleast_2d(xy)))


class PathGround:
    """The road surface along a path with hills: at each query, the local plane of the smoothed road below it.

    road_xyz (P, 3): points on the road surface (z up), in order along the path, about 1 m apart. smooth_points: the
    height smoothing's Gaussian width, in points, so metres at that spacing only: the KITTI twin gives one point per
    frame (0-2.6 m apart), which widens it on fast roads and narrows it where the car is slow (kept so: a width in
    metres would change every rendered KITTI-motion image).
    """

    def __init__(self, road_xyz: np.ndarray, smooth_points: float = 8.0, fit_half_m: float = 15.0):
        road = np.asarray(road_xyz, dtype=float)
        z = gaussian_filter1d(road[:, 2], smooth_points, mode="nearest")
        self._xy = road[:, :2]
        self._z = z
        self._tree = cKDTree(self._xy)
        step = np.linalg.norm(np.diff(self._xy, axis=0), axis=1)
        s = np.concatenate([[0.0], np.cumsum(step)])
        half = max(1, int(fit_half_m / max(np.median(step), 1e-3)))
        n = len(road)
        normals = np.empty((n, 3))
        for i in range(n):
            lo, hi = max(0, i - half), min(n, i + half + 1)
            if hi - lo < 3 or s[hi - 1] - s[lo] < 1.0:
                normals[i] = (0.0, 0.0, 1.0)
                continue
            # slope along the road from a line fit of height against arc length; no cross slope
            tangent = self._xy[hi - 1] - self._xy[lo]
            tangent /= np.linalg.norm(tangent)
            slope = np.polyfit(s[lo:hi], z[lo:hi], 1)[0]
            t3 = np.array([tangent[0], tangent[1], slope])
            side = np.array([-tangent[1], tangent[0], 0.0])
            nrm = np.cross(t3, side)
            normals[i] = nrm / np.linalg.norm(nrm)
        self._normals = normals

    def plane(self, position: np.ndarray) -> tuple[np.ndarray, float]:
        _, i = self._tree.query(np.asarray(position)[:2])
        n = self._normals[i]
        return n, float(n @ np.array([self._xy[i, 0], self._xy[i, 1], self._z[i]]))

    def height(self, xy: np.ndarray) -> np.ndarray:
        xy = np.atleast_2d(xy)
        _, i = self._tree.query(xy)
        return self._z[i]


@dataclass(frozen=True)
class World:
    """Rectangles (solid ones and decals), the ground model, and the seed of textures and sky."""

    rects: Rects
    ground: object
    texture_seed: int

    def __post_init__(self):
        object.__setattr__(self, "_tree", cKDTree(self.rects.centers) if len(self.rects) else None)

    def near(self, position: np.ndarray, radius_m: float) -> np.ndarray:
        """Indices of the rectangles whose centre lies within radius_m (+ their own half diagonal) of position."""
        if self._tree is None:
            return np.zeros(0, int)
        idx = np.array(self._tree.query_ball_point(np.asarray(position, float), radius_m + self._max_radius),
                       dtype=int)
        return idx

    @property
    def _max_radius(self) -> float:
        return float(self.rects.radii.max()) if len(self.rects) else 0.0


# ---------------------------------------------------------------- building a world along a path
def resample_path(xyz: np.ndarray, step_m: float = 1.0, extend_m: float = 100.0) -> np.ndarray:
    """Points every step_m along the polyline xyz (P, 3) (stops removed), extended straight by extend_m at both ends.

    Returns (Q, 3); a path shorter than 1 m becomes a straight line along x through its first point.
    """
    xyz = np.asarray(xyz, dtype=float)
    step = np.linalg.norm(np.diff(xyz[:, :2], axis=0), axis=1)
    keep = np.concatenate([[True], step > 1e-3])
    xyz = xyz[keep]
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xyz[:, :2], axis=0), axis=1))])
    if s[-1] < 1.0:
        xyz = np.array([xyz[0], xyz[0] + [1.0, 0.0, 0.0]])
        s = np.array([0.0, 1.0])
    q = np.arange(0.0, s[-1] + 1e-9, step_m)
    pts = np.stack([np.interp(q, s, xyz[:, i]) for i in range(3)], axis=1)
    k = max(1, int(5.0 / step_m))
    d0 = pts[0] - pts[min(k, len(pts) - 1)]
    d1 = pts[-1] - pts[max(len(pts) - 1 - k, 0)]
    d0[2] = d1[2] = 0.0
    d0 /= max(np.linalg.norm(d0), 1e-9)
    d1 /= max(np.linalg.norm(d1), 1e-9)
    ext = np.arange(step_m, extend_m + 1e-9, step_m)[:, None]
    return np.concatenate([(pts[0] + ext * d0)[::-1], pts, pts[-1] + ext * d1])


def build_world(path_xyz: np.ndarray, cfg: WorldConfig, rng: np.random.Generator, ground=None,
                low_texture: bool = False, texture_seed: int | None = None) -> World:
    """A world along the path path_xyz (P, 3) (road-level points, z up), seeded by rng.

    ground: FlatGround() (default) or a PathGround; low_texture drops the lane markings and most objects.
    """
    ground = ground or FlatGround()
    path = resample_path(path_xyz)
    xy = path[:, :2]
    tree = cKDTree(xy)
    s_path = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
    tangent = np.gradient(xy, axis=0)
    tangent /= np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-9)
    left = np.stack([-tangent[:, 1], tangent[:, 0]], axis=1)

    def at(s: float):
        i = int(np.clip(np.searchsorted(s_path, s), 0, len(xy) - 1))
        return xy[i], tangent[i], left[i]

    def clear(points_xy: np.ndarray, margin: float) -> bool:
        d, _ = tree.query(points_xy)
        return bool(d.min() >= margin)

    def footprint(center, yaw, hx, hy, step=0.5):
        c, s = np.cos(yaw), np.sin(yaw)
        u, v = np.array([c, s]), np.array([-s, c])
        ts = np.linspace(-1, 1, max(3, int(2 * max(hx, hy) / step) + 1))[:, None]
        edges = [center + u * hx + v * hy * ts, center - u * hx + v * hy * ts,
                 center + v * hy + u * hx * ts, center - v * hy + u * hx * ts]
        return np.concatenate(edges)

    parts = []
    total = s_path[-1]
    # buildings: rows of boxes on both sides
    for side in (1.0, -1.0):
        s = rng.uniform(0.0, 10.0)
        while s < total:
            length = rng.uniform(*cfg.building_length_m)
            if rng.random() < cfg.building_probability:
                setback = rng.uniform(*cfg.building_setback_m)
                depth = rng.uniform(8.0, 16.0)
                p0, _, _ = at(s)
                p1, _, _ = at(s + length)
                chord = p1 - p0
                if np.linalg.norm(chord) > 0.5 * length:
                    yaw = np.arctan2(chord[1], chord[0])
                    mid, _, lft = at(s + 0.5 * length)
                    normal = np.array([-np.sin(yaw), np.cos(yaw)]) * side
                    center = mid + normal * (setback + 0.5 * depth)
                    hx, hy = 0.5 * length, 0.5 * depth
                    if clear(footprint(center, yaw, hx, hy), max(cfg.clearance_m, 0.6 * setback)):
                        z0 = float(ground.height(center)[0]) - 2.0
                        height = rng.uniform(*cfg.building_height_m)
                        mat = tx.FACADE if rng.random() < 0.5 else tx.FACADE2
                        parts.append(box_rects(center, yaw, (hx, hy), z0, z0 + 2.0 + height, mat,
                                               rng.uniform(0.55, 1.0), rng))
            s += length + rng.uniform(*cfg.building_gap_m)

    n_objects = int(round(cfg.objects_per_100m * total / 100.0 * (0.25 if low_texture else 1.0)))
    for _ in range(n_objects):
        s = rng.uniform(0.0, total)
        p, t, lft = at(s)
        side = rng.choice([-1.0, 1.0])
        if rng.random() < 0.6:  # parked car
            hx, hy, h = rng.uniform(1.9, 2.4), rng.uniform(0.85, 1.0), rng.uniform(1.3, 1.8)
            yaw = np.arctan2(t[1], t[0]) + rng.normal(0.0, 0.05)
            offset = rng.uniform(3.2, 5.0)
        else:  # crate / bin / kiosk
            hx = hy = rng.uniform(0.4, 1.2)
            h = rng.uniform(0.8, 2.5)
            yaw = rng.uniform(0, np.pi)
            offset = rng.uniform(3.5, 6.5)
        center = p + lft * side * (offset + hy)
        if clear(footprint(center, yaw, hx, hy, 0.25), cfg.clearance_m):
            z0 = float(ground.height(center)[0]) - 0.3
            parts.append(box_rects(center, yaw, (hx, hy), z0, z0 + 0.3 + h, tx.OBJECT, rng.uniform(0.4, 1.0), rng))

    n_poles = int(round(cfg.poles_per_100m * total / 100.0))
    for _ in range(n_poles):
        s = rng.uniform(0.0, total)
        p, t, lft = at(s)
        center = p + lft * rng.choice([-1.0, 1.0]) * rng.uniform(3.5, 6.0)
        if clear(center[None], cfg.clearance_m):
            z0 = float(ground.height(center)[0]) - 0.3
            h = rng.uniform(4.0, 8.0)
            parts.append(box_rects(center, rng.uniform(0, np.pi), (0.12, 0.12), z0, z0 + 0.3 + h, tx.POLE,
                                   rng.uniform(0.5, 1.0), rng, top=False))
            if rng.random() < 0.4:  # a sign near the top
                parts.append(box_rects(center, np.arctan2(t[1], t[0]) + np.pi / 2, (0.05, 0.45), z0 + h - 1.0,
                                       z0 + h - 0.2, tx.OBJECT, 1.0, rng))

    if cfg.lane_markings and not low_texture:
        parts.append(_lane_markings(path, s_path, tangent, left, ground))
    rects = Rects.concat(parts)
    return World(rects, ground, int(rng.integers(0, 2**31 - 1)) if texture_seed is None else texture_seed)


def _lane_markings(path, s_path, tangent, left, ground) -> Rects:
    """Dashed centre line 1.8 m left of the path, solid edge lines 1.9 m right and 5.4 m left; decals on the road."""
    origins, e1s, sizes = [], [], []
    total = s_path[-1]
    for offset, piece, period in ((1.8, 3.0, 9.0), (-1.9, 4.0, 4.0), (5.4, 4.0, 4.0)):
        for s0 in np.arange(0.0, total - piece, period):
            i0, i1 = np.searchsorted(s_path, [s0, s0 + piece])
            i1 = min(i1, len(path) - 1)
            a = path[i0, :2] + left[i0] * offset
            b = path[i1, :2] + left[i1] * offset
            chord = b - a
            length = np.linalg.norm(chord)
            if length < 0.5 * piece:
                continue
            e1 = np.array([chord[0], chord[1], 0.0]) / length
            e2 = np.array([-e1[1], e1[0], 0.0])
            z = float(ground.height(a)[0])
            origins.append(np.array([a[0], a[1], z]) - e2 * 0.075)
            e1s.append(e1)
            sizes.append((length, 0.15))
    if not origins:
        return empty_rects()
    k = len(origins)
    e1s = np.array(e1s)
    e2s = np.stack([-e1s[:, 1], e1s[:, 0], np.zeros(k)], axis=1)
    return make_rects(origins, e1s, e2s, sizes, np.full(k, tx.MARKING), np.zeros((k, 2)), np.full(k, 1.0),
                      decal=True)
