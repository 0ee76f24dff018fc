"""
A renderer for worlds of textured planes (road, facades, walls), pinhole camera, OpenCV warps.

Each plane is cut into tiles; a tile is drawn with one homography (texture -> image) when it is
entirely in front of the camera, far tiles first (painter's algorithm). Tiles crossing the near
plane are skipped, so keep tiles small near the camera's path.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from vio_ros.core.distortion import undistort_pixels
from vio_ros.core.geometry import Array

Image = NDArray[np.uint8]

MALAGA_K = np.array([[621.18428, 0.0, 404.0076], [0.0, 621.18428, 309.05989], [0.0, 0.0, 1.0]])


@dataclass
class PinholeCamera:
    """Pinhole intrinsics K (3x3) [px] and the image size [px]."""

    K: Array = field(default_factory=lambda: MALAGA_K.copy())
    width: int = 800
    height: int = 600
    near_m: float = 0.3  # tiles with a corner closer than this (along z) are not drawn

    def project(self, p_C: Array) -> Array:
        """Project camera-frame points (N, 3) to pixels (N, 2)."""
        uvw = p_C @ self.K.T
        return uvw[:, :2] / uvw[:, 2:3]


@dataclass
class Plane:
    """
    A textured rectangle ``origin + a*u + b*v``, a in [0, size[0]], b in [0, size[1]] [m].

    ``texture`` (H, W) uint8 spans the whole rectangle (texel (0, 0) at ``origin``).
    """

    origin: Array
    u: Array
    v: Array
    size: tuple[float, float]
    texture: Image
    tile_m: float = 4.0  # tile edge [m]
    _tiles: _Tiles | None = field(default=None, init=False, repr=False, compare=False)

    def point(self, a: float, b: float) -> Array:
        """Return the world point at plane coordinates (a, b) [m]."""
        return self.origin + a * self.u + b * self.v

    def tiles(self) -> _Tiles:
        """Return this plane cut into tiles, computed once (do not change the plane after)."""
        if self._tiles is None:
            self._tiles = _Tiles.of(self)
        return self._tiles


@dataclass(frozen=True)
class _Tiles:
    """
    A plane's tiles, in the order the renderer draws ties (a-major, as the loops ran before).

    ``corners_W`` (T, 4, 3) [m]; ``crop`` (T, 4) int texel box (x0, y0, x1, y1) of each tile
    with a one-texel margin; ``src`` (T, 4, 2) float32 the tile's texel corners in its crop.
    """

    corners_W: Array
    crop: NDArray[np.int64]
    src: NDArray[np.float32]

    @staticmethod
    def of(pl: Plane) -> _Tiles:
        """Cut ``pl`` into its tiles."""
        th, tw = pl.texture.shape[:2]
        na = max(1, int(np.ceil(pl.size[0] / pl.tile_m)))
        nb = max(1, int(np.ceil(pl.size[1] / pl.tile_m)))
        da, db = pl.size[0] / na, pl.size[1] / nb
        corners, crops, srcs = [], [], []
        for i in range(na):
            for j in range(nb):
                a0, b0 = i * da, j * db
                corners.append([pl.point(a0, b0), pl.point(a0 + da, b0),
                                pl.point(a0 + da, b0 + db), pl.point(a0, b0 + db)])
                # texel rectangle of this tile
                x0, x1 = a0 / pl.size[0] * tw, (a0 + da) / pl.size[0] * tw
                y0, y1 = b0 / pl.size[1] * th, (b0 + db) / pl.size[1] * th
                # this tile's texels plus a one-texel margin (no seams between tiles)
                ix0, iy0 = max(int(np.floor(x0)) - 1, 0), max(int(np.floor(y0)) - 1, 0)
                ix1, iy1 = min(int(np.ceil(x1)) + 1, tw), min(int(np.ceil(y1)) + 1, th)
                crops.append((ix0, iy0, ix1, iy1))
                # texel centres: texel k covers [k, k+1) in plane units, its sample is k + 0.5
                srcs.append(np.array([[x0 - ix0, y0 - iy0], [x1 - ix0, y0 - iy0],
                                      [x1 - ix0, y1 - iy0], [x0 - ix0, y1 - iy0]],
                                     dtype=np.float32) - 0.5)
        return _Tiles(np.array(corners, dtype=np.float64), np.array(crops, dtype=np.int64),
                      np.array(srcs, dtype=np.float32))


def render(planes: list[Plane], R_WC: Array, p_WC: Array, camera: PinholeCamera,
           background: int = 0) -> Image:
    """
    Render the planes seen by a camera at pose (R_WC, p_WC).

    The camera frame is optical: x right, y down, z forward. The tiles of all planes are culled
    at once (in front of the near plane, overlapping the image); only the visible ones are
    warped, far tiles first.
    """
    R_CW = R_WC.T
    out = np.full((camera.height, camera.width), background, dtype=np.uint8)
    depth: list[Array] = []
    # texture, crop (x0, y0, x1, y1), tile corners in the texture, their pixels, image box
    drawn: list[tuple[Image, list[int], NDArray[np.float32], Array, list[int]]] = []
    for pl in planes:
        t = pl.tiles()
        n = len(t.corners_W)
        c_C = ((t.corners_W.reshape(-1, 3) - p_WC) @ R_CW.T).reshape(n, 4, 3)
        front = np.all(c_C[:, :, 2] >= camera.near_m, axis=1)
        idx = np.nonzero(front)[0]
        if len(idx) == 0:
            continue
        uv = camera.project(c_C[idx].reshape(-1, 3)).reshape(-1, 4, 2)
        lo, hi = uv.min(axis=1), uv.max(axis=1)
        seen = ((hi[:, 0] >= 0) & (lo[:, 0] <= camera.width)
                & (hi[:, 1] >= 0) & (lo[:, 1] <= camera.height))
        # the tile's bounding box in the image (a full-image warp per tile is slow)
        bx0 = np.maximum(np.floor(lo[:, 0]).astype(np.int64) - 1, 0)
        by0 = np.maximum(np.floor(lo[:, 1]).astype(np.int64) - 1, 0)
        bx1 = np.minimum(np.ceil(hi[:, 0]).astype(np.int64) + 2, camera.width)
        by1 = np.minimum(np.ceil(hi[:, 1]).astype(np.int64) + 2, camera.height)
        seen &= (bx1 > bx0) & (by1 > by0)
        ks = np.nonzero(seen)[0]
        boxes = np.column_stack([bx0[ks], by0[ks], bx1[ks], by1[ks]]).tolist()
        crops = t.crop[idx[ks]].tolist()
        dst = uv[ks].astype(np.float32) - 0.5
        for m, k in enumerate(ks):
            drawn.append((pl.texture, crops[m], t.src[idx[k]], dst[m], boxes[m]))
        depth.append(c_C[idx[ks], :, 2].mean(axis=1))
    if not drawn:
        return out
    order = np.argsort(-np.concatenate(depth), kind="stable")  # far first, ties as listed
    for m in order.tolist():
        tex, (ix0, iy0, ix1, iy1), src, dst_k, (bx0_, by0_, bx1_, by1_) = drawn[m]
        H = np.asarray(cv2.getPerspectiveTransform(src, dst_k), dtype=np.float64)
        shift = np.array([[1.0, 0.0, -bx0_], [0.0, 1.0, -by0_], [0.0, 0.0, 1.0]])
        roi = out[by0_:by1_, bx0_:bx1_].copy()
        cv2.warpPerspective(tex[iy0:iy1, ix0:ix1], shift @ H, (bx1_ - bx0_, by1_ - by0_),
                            dst=roi, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_TRANSPARENT)
        out[by0_:by1_, bx0_:bx1_] = roi
    return out


def procedural_texture(seed: int, shape: tuple[int, int] = (256, 256)) -> Image:
    """Make a grey texture with structure at several scales (corners for ORB to find)."""
    rng = np.random.default_rng(seed)
    h, w = shape
    acc = np.zeros((h, w), dtype=np.float32)
    for cells, weight in ((8, 0.5), (32, 0.3), (128, 0.2)):
        small = rng.random((max(2, h * cells // 256), max(2, w * cells // 256))).astype(np.float32)
        acc += weight * cv2.resize(small, (w, h), interpolation=cv2.INTER_NEAREST)
    return np.asarray(np.clip(acc * 255.0, 0, 255), dtype=np.uint8)


def tiled_texture(tex: Image, size_m: tuple[float, float], texel_m: float) -> Image:
    """
    Repeat ``tex`` to cover a plane of ``size_m`` at ``texel_m`` metres per texel.

    Long planes then keep a realistic texture density instead of a stretched one.
    """
    w = max(1, round(size_m[0] / texel_m))
    h = max(1, round(size_m[1] / texel_m))
    reps = (int(np.ceil(h / tex.shape[0])), int(np.ceil(w / tex.shape[1])))
    return np.ascontiguousarray(np.tile(tex, reps)[:h, :w])


@dataclass
class ImageEffects:
    """Camera imperfections applied to a rendered frame (all off by default)."""

    noise_sigma: float = 0.0  # additive Gaussian noise std [grey levels]
    blur_px: float = 0.0  # Gaussian blur std (defocus / motion) [px]
    brightness_sigma: float = 0.0  # per-frame gain random walk std (auto-exposure) [-]
    seed: int = 0


class EffectsPipeline:
    """Apply :class:`ImageEffects` frame after frame (the brightness gain is a random walk)."""

    def __init__(self, effects: ImageEffects) -> None:
        self.effects = effects
        self._rng = np.random.default_rng(effects.seed)
        self._gain = 1.0

    def __call__(self, image: Image) -> Image:
        """Return the frame with blur, gain and noise applied."""
        e = self.effects
        img: NDArray[Any] = image.astype(np.float32)
        if e.blur_px > 0:
            img = cv2.GaussianBlur(img, (0, 0), e.blur_px)
        if e.brightness_sigma > 0:
            self._gain = float(np.clip(self._gain + self._rng.normal(0, e.brightness_sigma),
                                       0.6, 1.4))
            img *= self._gain
        if e.noise_sigma > 0:
            img += self._rng.normal(0.0, e.noise_sigma, img.shape).astype(np.float32)
        return np.asarray(np.clip(img + 0.5, 0, 255), dtype=np.uint8)


def distortion_maps(K: Array, distortion: Array, width: int, height: int,
                    model: str = "radtan") -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """
    Make cv2.remap maps that turn an ideal pinhole image into a distorted one.

    ``model``: radtan or equidistant (:mod:`vio_ros.core.distortion`).

    For every output (distorted) pixel the maps hold the ideal pixel it sees.
    """
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    pts = np.stack([u.ravel(), v.ravel()], axis=1)
    ideal = undistort_pixels(pts, K, distortion, model).reshape(height, width, 2)
    ideal = ideal.astype(np.float32)
    return np.ascontiguousarray(ideal[:, :, 0]), np.ascontiguousarray(ideal[:, :, 1])


def photo_textures(photos: list[Image], size: int = 256) -> list[Image]:
    """Square texture patches from photographs: contrast-equalised quadrant crops, also mirrored."""
    out = []
    clahe = cv2.createCLAHE(clipLimit=2.0, tileGridSize=(8, 8))  # local contrast, as outdoors
    for ph in photos:
        ph = np.asarray(clahe.apply(ph), dtype=np.uint8)
        h, w = ph.shape[:2]
        c = min(h, w) // 2
        for y0, x0 in ((0, 0), (0, w - c), (h - c, 0), (h - c, w - c)):
            crop = cv2.resize(ph[y0:y0 + c, x0:x0 + c], (size, size),
                              interpolation=cv2.INTER_AREA)
            out.append(np.asarray(crop, dtype=np.uint8))
            out.append(np.ascontiguousarray(crop[:, ::-1]))
    return out
