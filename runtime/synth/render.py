"""Vectorised ray casting of a scene: a BGR image and exact per-pixel depth for one camera pose."""

from __future__ import annotations

import cv2
import numpy as np

from ..camera.intrinsics import CameraIntrinsics
from .city import Scene
from .route import GROUND_TEXEL_M, VIEW_RANGE_M
from .textures import mip_level

BINS_PER_PIXEL = 4  # slices of horizontal ray direction per pixel column
MAX_LAYERS = 4  # faces per slice a ray may see over the nearer ones
NEAR_M = 0.05


class Renderer:
    """Ray-casts a scene for one camera: a BGR image and exact per-pixel depth (inf for sky).

    ``render`` takes the pose of the camera drawn, in the world frame (camera 0's first pose):
    camera k of the rig at camera-0 pose ``T`` is ``T @ camera_offset_cam0(k)``.
    """

    def __init__(self, *, scene: Scene, intrinsics: CameraIntrinsics) -> None:
        self.scene = scene
        self.intrinsics = intrinsics
        k = intrinsics
        self._xn = (np.arange(k.width) - k.cx) / k.fx  # (W,) normalised image x of each column
        self._yn = (np.arange(k.height) - k.cy) / k.fy  # (H,)
        self._zeros = np.zeros((k.height, k.width), np.float32)
        atlas, ground = scene.atlas, scene.atlas.tiles["ground"]
        # Ground position in tile periods -> atlas coordinates at each mip level, looked up by level.
        self._ground_u_scale = atlas.scale_lut * ground.width
        self._ground_v_scale = atlas.scale_lut * ground.height
        self._ground_u_offset = ground.x * atlas.scale_lut + atlas.offset_x_lut
        self._ground_v_offset = ground.y * atlas.scale_lut + atlas.offset_y_lut

    def _affine(self, c: np.ndarray, rows: slice = slice(None)) -> np.ndarray:
        """(H, W) float32 image of c0 * xn + c1 * yn + c2 over pixels (the rows selected)."""
        row = (c[0] * self._xn + c[2]).astype(np.float32)
        col = (c[1] * self._yn[rows]).astype(np.float32)
        return np.add(col[:, None], row[None, :])

    def render(self, T_world_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Render the camera at ``T_world_cam``: ((H, W, 3) uint8 BGR, (H, W) float32 depth in m)."""
        scene, k = self.scene, self.intrinsics
        T = scene.T_scene_world @ np.asarray(T_world_cam, np.float64)
        R, o = T[:3, :3], T[:3, 3]
        # Ray d = R K^-1 [u, v, 1] has camera z = 1, so the ray parameter of a hit is its depth.
        # Its components are affine over pixels; c_* hold their coefficients over (xn, yn, 1).
        # Walls are handled in the camera's heading frame: f forward and l right, both horizontal.
        psi = np.arctan2(R[0, 2], R[2, 2])
        h, r = np.array([np.sin(psi), np.cos(psi)]), np.array([np.cos(psi), -np.sin(psi)])
        c_l = r[0] * R[0] + r[1] * R[2]
        c_f = h[0] * R[0] + h[1] * R[2]
        corners = np.array([[x, y, 1.0] for x in self._xn[[0, -1]] for y in self._yn[[0, -1]]])
        q_corner = (corners @ c_l) / (corners @ c_f)  # q = d_l / d_f: the ray's horizontal direction
        dq = 1.0 / (k.fx * BINS_PER_PIXEL)
        q_min = q_corner.min() - 2 * dq
        n_slices = int(np.ceil((q_corner.max() + 2 * dq - q_min) / dq)) + 1
        neg_mu, coef, vert = self._slice_tables(o, h, r, q_min, dq, n_slices)

        d_f = self._affine(c_f)
        sigma = self._affine((c_l - q_min * c_f) / dq) / d_f  # slice coordinate (q - q_min) / dq
        ry = self._affine(R[1]) / d_f  # metres down per metre forward
        nmu = cv2.remap(neg_mu, sigma, self._zeros, cv2.INTER_NEAREST)  # (H, W, 4)
        # The ray sees the first face of its slice whose top it passes under.
        layer = np.add(
            np.add(nmu[..., 0] >= ry, nmu[..., 1] >= ry, dtype=np.uint8),
            np.add(nmu[..., 2] >= ry, nmu[..., 3] >= ry, dtype=np.uint8),
            dtype=np.float32,
        )
        coef_px = cv2.remap(coef, sigma, layer, cv2.INTER_NEAREST)  # (H, W, 4)
        vert_px = cv2.remap(vert, sigma, layer, cv2.INTER_NEAREST)  # (H, W, 2)
        inv_s = coef_px[..., 0] * sigma + coef_px[..., 1]  # 1 / forward distance of the hit; 0: sky
        s_wall = 1.0 / np.maximum(inv_s, 1e-9)
        map_x = (coef_px[..., 2] * sigma + coef_px[..., 3]) * s_wall
        map_y = vert_px[..., 0] * (ry * s_wall) + vert_px[..., 1]
        inv_depth = inv_s * d_f

        grid = scene.grid
        slope_x, slope_z, y0 = scene.ground_plane(o[0], o[2])
        height = float(slope_x * o[0] + slope_z * o[2] + y0 - o[1])
        c_g = (R[1] - slope_x * R[0] - slope_z * R[2]) / height  # ground 1/depth, affine
        first = self._first_ground_row(c_g)
        if first < k.height:
            rows = slice(first, None)
            inv_g = self._affine(c_g, rows)
            t_g = 1.0 / np.maximum(inv_g, 1e-4)
            if scene.road is None:
                # Ground hit in periods of the ground tile, which repeats once per block.
                gx = self._affine(R[0] / grid.pitch_x, rows) * t_g + (o[0] / grid.pitch_x) % 1.0
                gz = self._affine(R[2] / grid.pitch_z, rows) * t_g + (o[2] / grid.pitch_z) % 1.0
            else:
                x = self._affine(R[0], rows) * t_g + np.float32(o[0])
                z = self._affine(R[2], rows) * t_g + np.float32(o[2])
                gx, gz = scene.road.tile_coords(x, z, near_xz=o[[0, 2]])
            gx -= np.floor(gx)
            gz -= np.floor(gz)
            # Texels per pixel: t / f across the view, growing with t^2 along it at grazing angles.
            # The mip level is taken per row, at the centre column: depth varies little along a
            # row at small roll, and it saves per-pixel work.
            t_row = 1.0 / np.maximum(c_g[0] * self._xn[k.width // 2] + c_g[1] * self._yn[rows] + c_g[2], 1e-4)
            stretch = 1.0 + t_row * abs(c_g[1])
            # A road's markings run along the view: the geometric mean of the footprints keeps a
            # line a few pixels wide sharp where the larger one would blur it into the asphalt.
            stretch = stretch if scene.road is None else np.sqrt(stretch)
            level = mip_level(t_row * stretch / (k.fy * GROUND_TEXEL_M))[:, None]
            u_g = gx * self._ground_u_scale[0, level] + self._ground_u_offset[0, level]
            v_g = gz * self._ground_v_scale[0, level] + self._ground_v_offset[0, level]
            if scene.road is None:
                ground = (inv_g > inv_depth[rows]).astype(np.float32)
                for dst, src in ((map_x[rows], u_g), (map_y[rows], v_g)):
                    dst += ground * (src - dst)
            else:
                # Where no face lies behind the ground, map_x holds -1e9 (sky): the blend above then
                # rounds the ground's atlas x to float32's spacing there, 64 texels. Copy instead.
                # (The grid path keeps the blend, so the training drives it renders stay as they were.)
                ground = inv_g > inv_depth[rows]
                np.copyto(map_x[rows], u_g, where=ground)
                np.copyto(map_y[rows], v_g, where=ground)
            np.maximum(inv_depth[rows], inv_g, out=inv_depth[rows])

        with np.errstate(divide="ignore"):
            depth = 1.0 / inv_depth
        image = cv2.remap(
            scene.atlas.image,
            map_x,
            map_y,
            cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=scene.sky_bgr,
        )
        return image, depth

    def _first_ground_row(self, c_g: np.ndarray) -> int:
        """The first image row where any pixel's ray meets the ground in front of the camera."""
        if c_g[1] <= 0:
            return 0
        # 1/depth is affine, so along a row it is largest at the first or last column.
        starts = [-(c_g[0] * xn + c_g[2]) / c_g[1] for xn in self._xn[[0, -1]]]
        row = np.floor(min(starts) * self.intrinsics.fy + self.intrinsics.cy)
        return int(np.clip(row, 0, self.intrinsics.height))

    def _slice_tables(self, o, h, r, q_min, dq, n_slices):
        """Per slice of horizontal direction, the faces a ray can see, nearest first.

        Returns ``neg_mu`` (1, S, 4): minus each visible face's cutoff, the rise per metre
        forward below which a ray meets it under its top; ``coef`` (L+1, S, 4) and ``vert``
        (L+1, S, 2): per layer and slice, the face's plane and texture coefficients in terms of
        the slice coordinate sigma (see ``render``), with the face's mip level folded in. Rows
        past a slice's last face hold sky.
        """
        walls, atlas = self.scene.walls, self.scene.atlas
        neg_mu = np.full((1, n_slices, MAX_LAYERS), -np.inf, np.float32)
        coef = np.tile(np.array([0.0, 0.0, 0.0, -1.0], np.float32), (MAX_LAYERS + 1, n_slices, 1))
        vert = np.tile(np.array([0.0, -1e7], np.float32), (MAX_LAYERS + 1, n_slices, 1))
        if len(walls) == 0:
            return neg_mu, coef, vert
        o_xz = o[[0, 2]]
        rel0, rel1 = walls.p0 - o_xz, walls.p1 - o_xz
        edge = walls.p1 - walls.p0
        facing = rel0[:, 0] * edge[:, 1] - rel0[:, 1] * edge[:, 0] < 0  # camera on the outward side
        mid_dist = np.hypot(*((rel0 + rel1) / 2).T) - np.hypot(*edge.T) / 2
        keep = np.flatnonzero((facing | walls.two_sided) & (mid_dist < VIEW_RANGE_M))
        l0, f0 = rel0[keep] @ r, rel0[keep] @ h
        l1, f1 = rel1[keep] @ r, rel1[keep] @ h
        front = (f0 > NEAR_M) | (f1 > NEAR_M)
        keep, l0, f0, l1, f1 = keep[front], l0[front], f0[front], l1[front], f1[front]
        # Clip what lies behind the camera off each face; only its slice range needs that.
        cl0, cf0, cl1, cf1 = l0.copy(), f0.copy(), l1.copy(), f1.copy()
        for la, fa, lb, fb in ((cl0, cf0, l1, f1), (cl1, cf1, l0, f0)):
            behind = fa < NEAR_M
            w = (NEAR_M - fa[behind]) / (fb[behind] - fa[behind])
            la[behind] += w * (lb[behind] - la[behind])
            fa[behind] = NEAR_M
        span = np.clip(np.stack([cl0 / cf0, cl1 / cf1]), q_min - 1.0, q_min + n_slices * dq + 1.0)
        k0 = np.maximum(np.ceil((span.min(axis=0) - q_min) / dq), 0).astype(np.int64)
        k1 = np.minimum(np.floor((span.max(axis=0) - q_min) / dq), n_slices - 1).astype(np.int64)
        count = k1 - k0 + 1
        seen = count > 0
        keep, l0, f0, l1, f1, k0, count = (a[seen] for a in (keep, l0, f0, l1, f1, k0, count))
        if len(keep) == 0:
            return neg_mu, coef, vert

        # Each face's plane n . X = c in heading coordinates; along a ray X = s (q, 1).
        n_l, n_f = f1 - f0, -(l1 - l0)
        c = n_l * l0 + n_f * f0
        alpha, beta = n_l / c, n_f / c  # 1 / s = alpha q + beta
        seg_len = np.hypot(n_l, n_f)
        e_l, e_f = (l1 - l0) / seg_len, (f1 - f0) / seg_len
        texel = walls.texel_m[keep]
        # Atlas x at level 0 is (a q + b) s: the face's u0 plus metres along it from p0, in texels.
        m = walls.u0[keep] * texel - (l0 * e_l + f0 * e_f)
        a, b = (e_l + m * alpha) / texel, (e_f + m * beta) / texel
        height_above = o[1] - walls.y_top[keep]  # of the face's top over the camera
        kappa = walls.v0[keep] + height_above / texel  # atlas y at level 0 is ry s / texel + kappa

        # One entry per (face, slice it covers), sorted by slice then distance.
        seg = np.repeat(np.arange(len(keep)), count)
        slc = k0[seg] + (np.arange(len(seg)) - np.repeat(np.cumsum(count) - count, count))
        q = q_min + slc * dq
        s = 1.0 / (alpha[seg] * q + beta[seg])  # forward distance of the hit at the slice centre
        ok = s > 0
        seg, slc, q, s = seg[ok], slc[ok], q[ok], s[ok]
        mu = np.clip(height_above[seg] / s, -1e3, 1e3)
        order = np.lexsort((s, slc))
        seg, slc, q, s, mu = seg[order], slc[order], q[order], s[order], mu[order]
        # A face shows only where it rises above every nearer face of its slice: a running max of
        # mu per slice (slices are offset apart so that one accumulate does them all).
        key = mu + slc * 1e4
        shown = key > np.concatenate([[-np.inf], np.maximum.accumulate(key)[:-1]])
        seg, slc, q, s, mu = seg[shown], slc[shown], q[shown], s[shown], mu[shown]
        first = np.concatenate([[True], slc[1:] != slc[:-1]])
        index = np.arange(len(slc))
        rank = index - np.maximum.accumulate(np.where(first, index, 0))
        top = rank < MAX_LAYERS
        seg, slc, q, s, mu, rank = seg[top], slc[top], q[top], s[top], mu[top], rank[top]

        # Texels per pixel: |dw/dq| / fx along the face, s / fy up it; that picks the mip level.
        ds_dq = -s * s * alpha[seg]
        dw_dq = e_l[seg] * (ds_dq * q + s) + e_f[seg] * ds_dq
        footprint = np.maximum(np.abs(dw_dq) / self.intrinsics.fx, s / self.intrinsics.fy) / texel[seg]
        level = mip_level(footprint.astype(np.float32))
        scale = atlas.scale_lut[0, level]
        off_x, off_y = atlas.offset_x_lut[0, level], atlas.offset_y_lut[0, level]
        big_a = a[seg] * scale + off_x * alpha[seg]  # level-l atlas x = (A q + B) s
        big_b = b[seg] * scale + off_x * beta[seg]
        neg_mu[0, slc, rank] = -mu
        coef[rank, slc] = np.stack(
            [alpha[seg] * dq, alpha[seg] * q_min + beta[seg], big_a * dq, big_a * q_min + big_b], axis=1
        )
        vert[rank, slc] = np.stack([scale / texel[seg], kappa[seg] * scale + off_y], axis=1)
        return neg_mu, coef, vert
