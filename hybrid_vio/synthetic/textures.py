"""Procedural, seamlessly tiling grey textures (one 512 x 512 tile per material) packed into an atlas for cv2.remap.

Texture coordinates are in texels: a surface point at (a, b) metres in its surface frame has texel coordinates
(a, b) * TEXELS_PER_M[material] + offset; tiles repeat every TILE texels. The atlas stores each tile with a
one-texel wrapped border so bilinear lookups at tile edges read the wrapped neighbour. A blurred copy of the atlas
serves distant, minified surfaces (a two-level mip map).
"""
from __future__ import annotations

import functools

import cv2
import numpy as np

TILE = 512
PAD = TILE + 2

GROUND, FACADE, FACADE2, OBJECT, POLE, MARKING, MARKER = range(7)
N_MATERIALS = 7
MATERIAL_NAMES = ("ground", "facade", "facade2", "object", "pole", "marking", "marker")
TEXELS_PER_M = np.array([25.0, 20.0, 20.0, 40.0, 50.0, 20.0, 128.0], dtype=np.float32)
# the marker tile (tests): on mid grey, a disk of radius MARKER_RADIUS_TEXELS (0.75 m) cut into black and white
# quadrants whose X-junction is at the tile centre: a point feature that any projection keeps a point
MARKER_RADIUS_TEXELS = 96.0


def _periodic_noise(rng: np.random.Generator, cells: int) -> np.ndarray:
    """(TILE, TILE) smooth noise in [0, 1] that tiles seamlessly; `cells` random values per side (divides TILE)."""
    grid = rng.random((cells, cells)).astype(np.float32)
    big = cv2.resize(np.tile(grid, (3, 3)), (3 * TILE, 3 * TILE), interpolation=cv2.INTER_CUBIC)
    return big[TILE:2 * TILE, TILE:2 * TILE]


def _octaves(rng: np.random.Generator, cells_and_weights) -> np.ndarray:
    out = np.zeros((TILE, TILE), np.float32)
    total = 0.0
    for cells, weight in cells_and_weights:
        out += weight * _periodic_noise(rng, cells)
        total += weight
    out /= total
    return (out - out.mean()) / (out.std() + 1e-6)


def _ground(rng) -> np.ndarray:
    """Asphalt: fine grain, patches and a few dark cracks / tar lines."""
    tex = (0.45 + 0.05 * _octaves(rng, [(128, 1.0), (64, 1.0)]) + 0.06 * _octaves(rng, [(32, 1.0), (16, 1.0)])
           + 0.04 * _octaves(rng, [(8, 1.0)]))
    for _ in range(10):  # tar seams and patches give corners to track
        x0, y0 = rng.integers(0, TILE, 2)
        w, h = rng.integers(20, 160, 2)
        tex_roll = np.roll(np.roll(tex, -y0, 0), -x0, 1)
        tex_roll[:h, :w] += rng.uniform(-0.12, 0.08)
        tex = np.roll(np.roll(tex_roll, y0, 0), x0, 1)
    for _ in range(6):
        pts = np.cumsum(rng.normal(0, 12, (12, 2)), axis=0) + rng.integers(0, TILE, 2)
        canvas = np.zeros((3 * TILE, 3 * TILE), np.float32)
        cv2.polylines(canvas, [(pts + TILE).astype(np.int32)], False, 1.0, 2)
        crack = sum(canvas[i * TILE:(i + 1) * TILE, j * TILE:(j + 1) * TILE] for i in range(3) for j in range(3))
        tex -= 0.15 * np.clip(crack, 0, 1)
    return tex


def _facade(rng, pitch_texels: int, window: tuple[int, int]) -> np.ndarray:
    """Brick/plaster noise and a grid of windows whose panes vary in darkness."""
    tex = 0.55 + 0.05 * _octaves(rng, [(128, 1.0), (32, 1.0)]) + 0.06 * _octaves(rng, [(8, 1.0)])
    n = TILE // pitch_texels
    ww, wh = window
    pane_noise = _periodic_noise(rng, 64)
    for i in range(n):
        for j in range(n):
            y, x = i * pitch_texels + (pitch_texels - wh) // 2, j * pitch_texels + (pitch_texels - ww) // 2
            tex[y - 3:y + wh + 3, x - 3:x + ww + 3] = 0.75  # frame
            tex[y:y + wh, x:x + ww] = rng.uniform(0.08, 0.4) + 0.05 * pane_noise[y:y + wh, x:x + ww]
            tex[y + wh // 2 - 1:y + wh // 2 + 1, x:x + ww] = 0.7  # transom
    return tex


def _object(rng) -> np.ndarray:
    tex = 0.5 + 0.12 * _octaves(rng, [(16, 1.0), (32, 0.7)])
    for _ in range(12):
        y = int(rng.integers(0, TILE - 20))
        tex[y:y + int(rng.integers(4, 20)), :] += rng.uniform(-0.2, 0.2)
    return tex


def _pole(rng) -> np.ndarray:
    tex = 0.35 + 0.05 * _octaves(rng, [(64, 1.0)])
    for y in range(0, TILE, 64):
        tex[y:y + 12, :] = 0.8  # reflective bands
    return tex


def _marking(rng) -> np.ndarray:
    return 0.9 + 0.03 * _octaves(rng, [(64, 1.0)])


def _marker() -> np.ndarray:
    yy, xx = np.mgrid[0:TILE, 0:TILE].astype(np.float32)
    c = TILE / 2.0 - 0.5  # the centre of the tile in texel-centre coordinates (between texels 255 and 256)
    inside = np.clip(MARKER_RADIUS_TEXELS + 0.5 - np.hypot(xx - c, yy - c), 0.0, 1.0)
    checker = np.sign(xx - c) * np.sign(yy - c)
    return (0.5 + 0.5 * inside * checker).astype(np.float32)


def _pad_wrap(tile: np.ndarray) -> np.ndarray:
    return np.pad(tile, 1, mode="wrap")


@functools.lru_cache(maxsize=4)
def texture_atlas(seed: int) -> "TextureAtlas":
    """The atlas of a seed, built once per process (its arrays are read-only)."""
    return TextureAtlas(seed)


class TextureAtlas:
    """All material tiles side by side, `fine` and a blurred `coarse` copy, float32 (PAD, PAD * N_MATERIALS)."""

    def __init__(self, seed: int):
        rng = np.random.default_rng(seed)
        tiles = [_ground(rng), _facade(rng, 64, (26, 32)), _facade(rng, 80, (50, 40)), _object(rng), _pole(rng),
                 _marking(rng), _marker()]
        tiles = [np.clip(t, 0.0, 1.0).astype(np.float32) for t in tiles]
        self.mean = np.array([t.mean() for t in tiles], dtype=np.float32)
        self.fine = np.concatenate([_pad_wrap(t) for t in tiles], axis=1)
        coarse = [cv2.GaussianBlur(np.pad(t, 16, mode="wrap"), (0, 0), 2.5)[16:-16, 16:-16] for t in tiles]
        self.coarse = np.concatenate([_pad_wrap(t) for t in coarse], axis=1)
        for a in (self.mean, self.fine, self.coarse):
            a.setflags(write=False)

    def lookup(self, material: np.ndarray, u_texel: np.ndarray, v_texel: np.ndarray,
               texels_per_pixel: np.ndarray) -> np.ndarray:
        """Texture values (same shape) at texel coordinates, filtered for the pixel footprint in texels."""
        u = (np.mod(u_texel, TILE) + (1.0 + PAD * material)).astype(np.float32)
        v = (np.mod(v_texel, TILE) + 1.0).astype(np.float32)
        fine = cv2.remap(self.fine, u, v, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        coarse = cv2.remap(self.coarse, u, v, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        w = np.clip((texels_per_pixel - 1.0) * (1.0 / 3.0), 0.0, 1.0)
        tex = fine + w * (coarse - fine)
        # beyond what the blurred level can hold, fade towards the tile mean (no shimmering far away)
        mean = self.mean[material]
        fade = 1.0 / (1.0 + (texels_per_pixel * (1.0 / 12.0)) ** 2)
        return mean + (tex - mean) * fade


def sky_texture(seed: int, height: int = 128, width: int = 1024) -> np.ndarray:
    """(height, width) cloud noise in [-1, 1]-ish over (elevation 0..90 deg, azimuth 0..360 deg), wraps in azimuth."""
    rng = np.random.default_rng(seed)
    grid = rng.random((8, 64)).astype(np.float32)
    big = cv2.resize(np.tile(grid, (1, 3)), (3 * width, height), interpolation=cv2.INTER_CUBIC)[:, width:2 * width]
    fine = cv2.resize(np.tile(rng.random((16, 128)).astype(np.float32), (1, 3)), (3 * width, height),
                      interpolation=cv2.INTER_CUBIC)[:, width:2 * width]
    tex = big + 0.4 * fine
    return ((tex - tex.mean()) / (tex.std() + 1e-6)).astype(np.float32)


def puddle_texture(seed: int) -> np.ndarray:
    """(TILE, TILE) puddle mask in [0, 1] (1 = standing water), tiling seamlessly; applied at 0.1 m per texel."""
    rng = np.random.default_rng(seed)
    n = _octaves(rng, [(8, 1.0), (16, 0.5)])
    return np.clip((n - 0.1) * 2.0, 0.0, 1.0).astype(np.float32)
