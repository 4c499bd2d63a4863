"""Per-pixel ray casting of the world through a pinhole camera, vectorised in numpy; procedural textures via cv2.remap.

Pixel (u, v) (integer coordinates at pixel centres, the OpenCV convention) looks along the camera-frame ray
d = K^-1 [u, v, 1], so the ray parameter of a hit is its depth (camera z). Per frame:
1. the ground plane is intersected by every ray;
2. each rectangle that survives culling (range, back face, near-plane clipped projection inside the image) is
   intersected inside its projected bounding box only, with a depth test;
3. lane-marking decals overwrite the ground where the ground is what a pixel sees;
4. wet ground: the rectangles mirrored in the ground plane are cast for the ground pixels (hits beyond the ground),
   which is the mirror image of the world, and blended by a Fresnel term and a puddle mask;
5. deferred shading: texture lookup (two-level mip by the pixel footprint), albedo x (ambient + sun lambert),
   haze with distance, and the sky (gradient + clouds by direction) where nothing was hit.
Output: radiance (H, W) float32, about 0..1; `hybrid_vio.synthetic.conditions` turns it into a grey image.

Colour (`render_color`): the same radiance times a chroma per surface (RGB factors of luminance 1, ITU-R BT.601
weights, so the grey version of a colour image is the grey image), drawn once per world from its texture seed
from palettes per material (brick, plaster, concrete facades; car paints; asphalt; white and yellow markings; a
blue sky), and faded towards the sky's colour with the haze. Rendering grey draws nothing of it: grey images do
not change with the colour option.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from hybrid_vio.sequence import CameraIntrinsics
from hybrid_vio.synthetic import textures as tx
from hybrid_vio.synthetic.world import Rects, World

GROUND_ID, SKY_ID, FIRST_RECT_ID = 0, 1, 2
NEAR_M = 0.05
F32 = np.float32
LUMA = np.array([0.299, 0.587, 0.114])  # ITU-R BT.601, as OpenCV's RGB -> grey
SKY_RGB = (0.78, 0.96, 1.50)
GROUND_RGB = ((0.96, 0.99, 1.08), (1.04, 1.0, 0.92))  # blue-grey and warm asphalt
PALETTES = {  # per material name of textures.MATERIAL_NAMES: RGB before normalisation to luminance 1
    "ground": GROUND_RGB,
    "facade": ((1.40, 0.86, 0.62), (1.18, 1.00, 0.74), (1.00, 1.00, 1.00), (0.94, 1.00, 1.12), (1.25, 0.95, 0.80)),
    "facade2": ((0.90, 1.08, 0.92), (1.10, 1.02, 0.80), (0.97, 1.00, 1.06), (1.30, 0.90, 0.75)),
    "object": ((1.90, 0.62, 0.55), (0.62, 0.92, 2.00), (1.00, 1.00, 1.00), (1.25, 1.12, 0.35), (0.70, 1.20, 0.80),
               (1.02, 1.00, 0.97)),
    "pole": ((1.00, 1.00, 1.00), (0.85, 1.10, 0.90)),
    "marking": ((1.00, 1.00, 1.00), (1.00, 1.00, 1.00), (1.30, 1.08, 0.30)),
    "marker": ((1.00, 1.00, 1.00),),
}


def _luma_one(rgb) -> np.ndarray:
    rgb = np.asarray(rgb, dtype=float)
    return rgb / (rgb @ LUMA)[..., None]


def surface_chroma(materials: np.ndarray, seed: int) -> np.ndarray:
    """(2 + K, 3) float32 chroma of luminance 1 per surface id (ground, sky, then the K rectangles of `materials`),
    drawn from its own generator of `seed`, with a small jitter per rectangle."""
    rng = np.random.default_rng([seed, 0xC010])
    rows = [_luma_one(GROUND_RGB[int(rng.integers(len(GROUND_RGB)))]), _luma_one(SKY_RGB)]
    for m in materials:
        palette = PALETTES[tx.MATERIAL_NAMES[int(m)]]
        rgb = np.asarray(palette[int(rng.integers(len(palette)))]) * rng.uniform(0.95, 1.05, 3)
        rows.append(_luma_one(rgb))
    return np.stack(rows).astype(F32)


@dataclass(frozen=True)
class RenderBuffers:
    """radiance (H, W) float32; depth_m (H, W) camera-z depth of the surface seen (inf: sky); surface (H, W) int32:
    -2 sky, -1 ground, k >= 0 rectangle k of world.rects (decals included)."""

    radiance: np.ndarray
    depth_m: np.ndarray
    surface: np.ndarray


@dataclass(frozen=True)
class Lighting:
    """How the scene is lit and how the sky looks (radiance units, about 0..1)."""

    sun: float
    ambient: float
    sun_elevation_deg: float
    sky_horizon: float
    sky_zenith: float
    cloud_contrast: float
    haze_m: float
    ground_albedo: float


LIGHTING = {
    "day": Lighting(sun=0.55, ambient=0.5, sun_elevation_deg=40.0, sky_horizon=0.92, sky_zenith=0.7,
                    cloud_contrast=0.08, haze_m=600.0, ground_albedo=0.9),
    "overcast": Lighting(sun=0.0, ambient=0.8, sun_elevation_deg=40.0, sky_horizon=0.85, sky_zenith=0.8,
                         cloud_contrast=0.025, haze_m=180.0, ground_albedo=0.85),
    "low_light": Lighting(sun=0.0, ambient=0.75, sun_elevation_deg=5.0, sky_horizon=0.7, sky_zenith=0.45,
                          cloud_contrast=0.03, haze_m=250.0, ground_albedo=0.8),
}


def intrinsics_from_fov(width: int, height: int, hfov_deg: float) -> CameraIntrinsics:
    """Square-pixel pinhole camera with the principal point at the image centre ((W-1)/2, (H-1)/2)."""
    f = 0.5 * width / np.tan(0.5 * np.deg2rad(hfov_deg))
    return CameraIntrinsics(float(f), float(f), 0.5 * (width - 1), 0.5 * (height - 1), width, height)


def scale_intrinsics(cam: CameraIntrinsics, width: int, height: int) -> CameraIntrinsics:
    """The intrinsics of an image resized from cam.width x cam.height to width x height (pixel-centre convention).
    The distortion coefficients act on normalised coordinates, so they stay as they are."""
    sx, sy = width / cam.width, height / cam.height
    return CameraIntrinsics(cam.fx * sx, cam.fy * sy, (cam.cx + 0.5) * sx - 0.5, (cam.cy + 0.5) * sy - 0.5,
                            width, height, cam.distortion, cam.distortion_model)


REMAP_MAX_COLUMNS = 32_000  # cv2.remap's maps must be narrower than SHRT_MAX (32,767) columns


def _remap_points(image: np.ndarray, mu: np.ndarray, mv: np.ndarray) -> np.ndarray:
    """cv2.remap of image at the points (mu, mv) (M,) (bilinear, wrapping): (M,), in rows of REMAP_MAX_COLUMNS
    (a single row of a large image's sky pixels would pass OpenCV's limit)."""
    n = len(mu)
    if n == 0:
        return np.zeros(0, F32)
    cols = min(n, REMAP_MAX_COLUMNS)
    rows = -(-n // cols)
    pad = rows * cols - n
    mu_map = np.pad(mu, (0, pad)).reshape(rows, cols)
    mv_map = np.pad(mv, (0, pad)).reshape(rows, cols)
    return cv2.remap(image, mu_map, mv_map, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP).reshape(-1)[:n]


class Renderer:
    """Renders `world` through camera `cam` (CameraIntrinsics, no distortion: a pinhole camera).

    light: a key of LIGHTING; wet: mirror reflections on the ground; texture_contrast scales every texture's
    deviation from its mean (low-texture scenes); max_range_m: farthest surface drawn.
    """

    def __init__(self, world: World, cam: CameraIntrinsics, light: str = "day", wet: bool = False,
                 wet_reflectivity: float = 0.7, texture_contrast: float = 1.0, max_range_m: float = 150.0,
                 sun_azimuth_rad: float = 0.8):
        if any(cam.distortion):  # the images would be undistorted while their calibration says otherwise
            raise ValueError(f"the renderer draws a pinhole camera; this one has {cam.distortion_model} distortion")
        self.world = world
        self.cam = cam
        self.light = LIGHTING[light]
        self.wet = wet
        self.wet_reflectivity = wet_reflectivity
        self.max_range_m = max_range_m
        h, w = cam.height, cam.width
        uu, vv = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
        self._d_cam = np.stack([(uu - cam.cx) / cam.fx, (vv - cam.cy) / cam.fy, np.ones_like(uu)]).astype(F32)
        self._dnorm = np.linalg.norm(self._d_cam, axis=0).astype(F32)
        self._f = float(min(cam.fx, cam.fy))
        self.atlas = tx.texture_atlas(world.texture_seed)
        self._sky = tx.sky_texture(world.texture_seed + 1)
        self._puddles = tx.puddle_texture(world.texture_seed + 2)

        r = world.rects
        el = np.deg2rad(self.light.sun_elevation_deg)
        sun_dir = np.array([np.cos(el) * np.cos(sun_azimuth_rad), np.cos(el) * np.sin(sun_azimuth_rad), np.sin(el)])
        lam = np.clip(r.normal @ sun_dir, 0.0, None)
        shade = r.albedo * (self.light.ambient + self.light.sun * lam)
        ground_albedo = self.light.ground_albedo * (0.55 if wet else 1.0)
        ground_shade = ground_albedo * (self.light.ambient + self.light.sun * np.sin(el))
        # per-id tables: 0 ground, 1 sky, 2.. rectangles
        self._shade = np.concatenate([[ground_shade, 1.0], shade]).astype(F32)
        self._material = np.concatenate([[tx.GROUND, tx.GROUND], r.material]).astype(np.int32)
        self._off_u = np.concatenate([[0.0, 0.0], r.tex_offset[:, 0]]).astype(F32)
        self._off_v = np.concatenate([[0.0, 0.0], r.tex_offset[:, 1]]).astype(F32)
        contrast = np.full(len(self._material), texture_contrast, F32)
        contrast[FIRST_RECT_ID:][r.material == tx.MARKER] = 1.0  # test markers keep their contrast
        self._contrast = contrast
        self._tpm = tx.TEXELS_PER_M
        self._chroma = None  # (2 + K, 3), drawn on the first colour frame

    # ------------------------------------------------------------ geometry
    def _visible(self, rects: Rects, idx: np.ndarray, o: np.ndarray, R_cw: np.ndarray,
                 max_range_m: float) -> list[tuple]:
        """(rect index, v0, v1, u0, u1, nearest depth) of the rectangles idx that face o and whose projection meets
        the image, nearest first."""
        if len(idx) == 0:
            return []
        O, e1, e2, n, size = rects.origin[idx], rects.e1[idx], rects.e2[idx], rects.normal[idx], rects.size[idx]
        front = ((o - O) * n).sum(1) > 1e-6
        a1, a2 = e1 * size[:, :1], e2 * size[:, 1:]
        corners = np.stack([O, O + a1, O + a1 + a2, O + a2], axis=1)  # (K, 4, 3)
        near_enough = np.linalg.norm(corners - o, axis=2).min(1) < max_range_m
        keep = front & near_enough
        if not keep.any():
            return []
        idx, corners = idx[keep], corners[keep]
        Xc = (corners - o) @ R_cw.T
        z = Xc[..., 2]
        infront = z > NEAR_M
        nxt = np.roll(np.arange(4), -1)
        z2, X2 = z[:, nxt], Xc[:, nxt]
        cross = infront != infront[:, nxt]
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (NEAR_M - z) / (z2 - z)
        clip_pts = Xc + t[..., None] * (X2 - Xc)
        pts = np.concatenate([np.where(infront[..., None], Xc, np.nan), np.where(cross[..., None], clip_pts, np.nan)],
                             axis=1)
        with np.errstate(divide="ignore", invalid="ignore"):
            u = self.cam.fx * pts[..., 0] / pts[..., 2] + self.cam.cx
            v = self.cam.fy * pts[..., 1] / pts[..., 2] + self.cam.cy
        has = np.isfinite(u).any(1)
        if not has.any():
            return []
        idx, u, v = idx[has], u[has], v[has]
        u0 = np.floor(np.nanmin(u, 1)).clip(0, self.cam.width)
        u1 = (np.ceil(np.nanmax(u, 1)) + 1).clip(0, self.cam.width)
        v0 = np.floor(np.nanmin(v, 1)).clip(0, self.cam.height)
        v1 = (np.ceil(np.nanmax(v, 1)) + 1).clip(0, self.cam.height)
        zmin = np.nanmin(pts[has][..., 2], 1)
        ok = (u1 > u0) & (v1 > v0)
        order = np.argsort(zmin[ok], kind="stable")
        return list(zip(idx[ok][order].tolist(), v0[ok][order].astype(int).tolist(),
                        v1[ok][order].astype(int).tolist(), u0[ok][order].astype(int).tolist(),
                        u1[ok][order].astype(int).tolist(), zmin[ok][order].tolist()))

    def _cast(self, rects: Rects, boxes, o: np.ndarray, D: np.ndarray, Z: np.ndarray, ID: np.ndarray,
              A: np.ndarray, B: np.ndarray, COS: np.ndarray, z_min: np.ndarray | None = None,
              only_id: int | None = None) -> None:
        """Intersect the rectangles of `boxes` with the rays D (3, H, W) from o; update the buffers in place.

        z_min: hits must lie beyond it (reflections); only_id: decals, written only where ID == only_id (no depth
        test against the surface they lie on).
        """
        if not boxes:
            return
        ids = np.array([b[0] for b in boxes])
        rel = rects.origin[ids] - o
        n, e1, e2 = rects.normal[ids], rects.e1[ids], rects.e2[ids]
        per = np.concatenate([n, e1, e2, (n * rel).sum(1, keepdims=True), (e1 * rel).sum(1, keepdims=True),
                              (e2 * rel).sum(1, keepdims=True), rects.size[ids]], axis=1).tolist()
        for (i, v0, v1, u0, u1, zmin), (nx, ny, nz, ax, ay, az, bx, by, bz, num, a0, b0, L1, L2) in zip(boxes, per):
            sl = (slice(v0, v1), slice(u0, u1))
            Zs = Z[sl]
            if only_id is None and zmin >= Zs.max():
                continue  # hidden behind what is already drawn
            dx, dy, dz = D[0][sl], D[1][sl], D[2][sl]
            den = _dot(nx, ny, nz, dx, dy, dz)
            lam = num / den
            a = _dot(ax, ay, az, dx, dy, dz)
            a *= lam
            a -= a0
            b = _dot(bx, by, bz, dx, dy, dz)
            b *= lam
            b -= b0
            m = (lam > 0) & (a >= 0) & (a <= L1) & (b >= 0) & (b <= L2)
            if only_id is None:
                m &= lam < Zs
                if z_min is not None:
                    m &= lam > z_min[sl]
                np.copyto(Zs, lam, where=m)
            else:
                m &= ID[sl] == only_id
            np.copyto(ID[sl], FIRST_RECT_ID + i, where=m)
            np.copyto(A[sl], a, where=m)
            np.copyto(B[sl], b, where=m)
            np.copyto(COS[sl], np.abs(den), where=m)

    def _ground(self, n_g: np.ndarray, d_g: float, o: np.ndarray, D: np.ndarray):
        """Ground hits: depth Z (inf where the ray misses), A, B = hit x, y relative to the camera, |n.d|."""
        den = _dot(n_g[0], n_g[1], n_g[2], D[0], D[1], D[2])
        num = F32(d_g - n_g @ o)  # < 0: the camera is above the ground
        with np.errstate(divide="ignore", invalid="ignore"):
            Z = num / den
        Z[~(Z > 0)] = np.inf
        Z[Z * self._dnorm > self.max_range_m * 2] = np.inf
        A, B = Z * D[0], Z * D[1]
        return Z, A, B, np.abs(den)

    # ------------------------------------------------------------ shading
    def _shade_pixels(self, ID, Z, A, B, COS, o) -> np.ndarray:
        mat = self._material[ID]
        tpm = self._tpm[mat]
        off_u, off_v = self._off_u[ID], self._off_v[ID]
        g = ID == GROUND_ID
        tg = float(self._tpm[tx.GROUND])
        off_u[g] = (o[0] * tg) % tx.TILE  # ground coordinates are relative to the camera
        off_v[g] = (o[1] * tg) % tx.TILE
        u = A * tpm + off_u
        v = B * tpm + off_v
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            footprint = Z * self._dnorm / (self._f * np.maximum(COS / self._dnorm, F32(0.02))) * tpm
            footprint = np.nan_to_num(footprint, nan=1e6, posinf=1e6)
        tex = self.atlas.lookup(mat, u, v, footprint)
        mean = self.atlas.mean[mat]
        val = (mean + (tex - mean) * self._contrast[ID]) * self._shade[ID]
        with np.errstate(invalid="ignore"):
            haze = np.exp(-np.nan_to_num(Z * self._dnorm, posinf=1e9) * F32(1.0 / self.light.haze_m))
        return val * haze + F32(self.light.sky_horizon) * (1 - haze)

    def _sky_values(self, dx, dy, dz, dn) -> np.ndarray:
        el = np.clip(dz / dn, 0.0, 1.0)
        az = np.arctan2(dy, dx)
        L = self.light
        base = L.sky_horizon + (L.sky_zenith - L.sky_horizon) * np.sqrt(el)
        h, w = self._sky.shape
        mu = ((az * (0.5 / np.pi)) % 1.0 * w).astype(F32)
        mv = (np.arcsin(el) * (2.0 / np.pi) * (h - 1)).astype(F32)
        return (base + L.cloud_contrast * _remap_points(self._sky, mu, mv)).astype(F32)

    # ------------------------------------------------------------ frame
    def render(self, T_world_cam: np.ndarray) -> np.ndarray:
        """Radiance (H, W) float32 seen by the camera at pose T_world_cam (4, 4) (render frame, z up)."""
        return self.render_buffers(T_world_cam).radiance

    def render_color(self, T_world_cam: np.ndarray) -> np.ndarray:
        """RGB radiance (H, W, 3) float32 at pose T_world_cam (4, 4): `render`'s radiance times the chroma of the
        surface seen, faded to the sky's chroma with the haze (see the module docstring)."""
        if self._chroma is None:
            self._chroma = surface_chroma(self.world.rects.material, self.world.texture_seed)
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            out, Z, ID = self._render(np.asarray(T_world_cam, dtype=float))
            haze = np.exp(-np.nan_to_num(Z * self._dnorm, posinf=1e9) * F32(1.0 / self.light.haze_m))[..., None]
        tint = haze * self._chroma[ID] + (1 - haze) * self._chroma[SKY_ID]
        return (out[..., None] * tint).astype(F32)

    def render_buffers(self, T_world_cam: np.ndarray) -> "RenderBuffers":
        """Radiance, depth and the surface seen at every pixel, for the camera at T_world_cam (4, 4)."""
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            out, Z, ID = self._render(np.asarray(T_world_cam, dtype=float))
        surface = np.where(ID == SKY_ID, -2, np.where(ID == GROUND_ID, -1, ID - FIRST_RECT_ID)).astype(np.int32)
        return RenderBuffers(out, np.where(ID == SKY_ID, np.inf, Z).astype(F32), surface)

    def _render(self, T: np.ndarray):
        R_wc, o = T[:3, :3], T[:3, 3]
        R_cw = R_wc.T
        D = np.tensordot(R_wc.astype(F32), self._d_cam, axes=1)
        n_g, d_g = self.world.ground.plane(o)
        Z, A, B, COS = self._ground(n_g, d_g, o, D)
        ID = np.where(np.isfinite(Z), GROUND_ID, SKY_ID).astype(np.int32)

        rects = self.world.rects
        cand = self.world.near(o, self.max_range_m)
        solid = cand[~rects.decal[cand]]
        decals = cand[rects.decal[cand]]
        self._cast(rects, self._visible(rects, solid, o, R_cw, self.max_range_m), o, D, Z, ID, A, B, COS)
        if len(decals):
            self._cast(rects, self._visible(rects, decals, o, R_cw, 40.0), o, D, Z, ID, A, B, COS,
                       only_id=GROUND_ID)
        ground = ID == GROUND_ID
        sky = ID == SKY_ID
        out = self._shade_pixels(ID, Z, A, B, COS, o)
        if sky.any():
            out[sky] = self._sky_values(D[0][sky], D[1][sky], D[2][sky], self._dnorm[sky])
        if self.wet and ground.any():
            out = self._wet(out, ground, Z, D, o, R_cw, n_g, d_g, solid)
        return out, Z, ID

    def _wet(self, out, ground, Zg, D, o, R_cw, n_g, d_g, solid) -> np.ndarray:
        rects = self.world.rects.subset(solid).mirrored(n_g, d_g)
        local = np.arange(len(solid))
        Z2 = np.where(ground, np.inf, 0.0).astype(F32)  # 0: no hit can pass the depth test
        ID2 = np.full(Z2.shape, SKY_ID, np.int32)
        A2, B2, C2 = (np.zeros(Z2.shape, F32) for _ in range(3))
        boxes = self._visible(rects, local, o, R_cw, self.max_range_m)
        self._cast(rects, boxes, o, D, Z2, ID2, A2, B2, C2, z_min=Zg)
        # local ids -> global ids of the original rectangles (same shading)
        hit = ID2 >= FIRST_RECT_ID
        ID2[hit] = FIRST_RECT_ID + solid[ID2[hit] - FIRST_RECT_ID]
        refl = self._shade_pixels(ID2, Z2, A2, B2, C2, o)
        miss = ground & ~hit
        if miss.any():  # the mirrored sky
            dx, dy, dz = D[0][miss], D[1][miss], D[2][miss]
            k = 2.0 * (n_g[0] * dx + n_g[1] * dy + n_g[2] * dz)
            refl[miss] = self._sky_values(dx - k * n_g[0], dy - k * n_g[1], dz - k * n_g[2], self._dnorm[miss])
        cos = np.clip(np.abs(_dot(n_g[0], n_g[1], n_g[2], D[0], D[1], D[2])) / self._dnorm, 0.0, 1.0)
        fresnel = 0.02 + 0.98 * (1.0 - cos) ** 5
        tu = ((o[0] + Zg * D[0]) * 10.0) % tx.TILE
        tv = ((o[1] + Zg * D[1]) * 10.0) % tx.TILE
        puddle = cv2.remap(self._puddles, np.nan_to_num(tu).astype(F32), np.nan_to_num(tv).astype(F32),
                           cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
        weight = np.clip((0.25 + 0.75 * puddle) * (0.3 + 0.7 * fresnel), 0.0, 1.0) * F32(self.wet_reflectivity)
        return np.where(ground, out + weight * (refl - out), out).astype(F32)


def _dot(nx, ny, nz, dx, dy, dz) -> np.ndarray:
    """nx dx + ny dy + nz dz for scalars n and float32 arrays d, skipping zero components."""
    out = None
    for c, d in ((nx, dx), (ny, dy), (nz, dz)):
        if c == 0.0:
            continue
        term = d * c
        if out is None:
            out = term
        else:
            out += term
    return out if out is not None else np.zeros_like(dx)
