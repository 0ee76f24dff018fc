"""
Worlds to render along a trajectory: a street (road and facades) built around a path.

The world is a list of :class:`Plane` with tiled textures: procedural, or photographs when given
(e.g. the real EuRoC frames in VIO_DATA_DIR).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import partial

import cv2
import numpy as np
from scipy.spatial import cKDTree

from vio_ros.core.geometry import Array, quats_to_rots
from vio_ros.core.sim.renderer import Image, Plane, procedural_texture, tiled_texture
from vio_ros.core.trajectory import Trajectory


@dataclass
class StreetOptions:
    """Geometry of the street built around a path (W z up)."""

    segment_m: float = 10.0  # length of one road/facade piece along the path [m]
    half_width_m: float = 8.0  # facades this far left and right of the path [m]
    facade_height_m: float = 12.0  # [m]
    road_height_m: float = -1.6  # road plane relative to the path (camera height) [m]
    texel_m: float = 0.04  # texture density [m per texel]
    road_tile_m: float = 2.0  # small road tiles: the road passes under the camera [m]
    overlap_m: float = 3.0  # pieces extend this far both ways (closes gaps at bends) [m]
    lead_m: float = 30.0  # the street starts this far behind the path's start [m]
    tail_m: float = 80.0  # ... and ends this far beyond the path's end [m]


def street_world(path: Trajectory, options: StreetOptions | None = None,
                 photos: Sequence[Image] = ()) -> list[Plane]:
    """Road and two facades along the positions of ``path`` (any pose frame, z up)."""
    o = options or StreetOptions()
    p = path.p
    # lead-in: extend the path backwards along its first heading
    moved = np.nonzero(np.linalg.norm(p - p[0], axis=1) > 1.0)[0]
    if len(moved):
        d0 = p[moved[0]] - p[0]
        d0 = d0 / np.linalg.norm(d0)
        d1 = p[-1] - p[moved[-1] - 1] if moved[-1] > 0 else d0
        d1 = d1 / max(float(np.linalg.norm(d1)), 1e-9)
    else:  # a standstill: the street runs along the body's initial heading (x axis)
        d0 = quats_to_rots(path.q[:1])[0][:, 0] * np.array([1.0, 1.0, 0.0])
        d0 = d0 / max(float(np.linalg.norm(d0)), 1e-9)
        d1 = d0
    p = np.vstack([p[0] - o.lead_m * d0, p, p[-1] + o.tail_m * d1])
    dist = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
    planes: list[Plane] = []
    textures = list(photos) or [procedural_texture(i, (256, 256)) for i in range(8)]
    # One texture per surface kind, anchored in the world: the road by its (x, y), each facade
    # side by its arc length along the path and height. Where pieces overlap (they do, by
    # overlap_m, to close bends) they show the same texels, so nothing pops between frames.
    road_tex, left_tex, right_tex = (textures[i % len(textures)] for i in (0, 3, 5))
    # the route's own corridor (a loop or a revisit crosses earlier streets): facades there go
    step = max(1, len(p) // max(1, int(dist[-1] / 1.0)))  # ~1 m spacing
    tree = cKDTree(p[::step, :2])
    dist_sub = dist[::step]
    for s0 in np.arange(0.0, dist[-1], o.segment_m):
        s1 = min(s0 + o.segment_m, dist[-1])
        if s1 - s0 < 0.5:
            break
        a = _at(p, dist, s0)
        b = _at(p, dist, s1)
        fwd = b - a  # follows the slope, so consecutive pieces meet without steps
        n = float(np.linalg.norm(fwd))
        if n < 1e-6 or np.hypot(fwd[0], fwd[1]) < 1e-6:
            continue
        fwd /= n
        left = np.array([-fwd[1], fwd[0], 0.0]) / np.hypot(fwd[0], fwd[1])
        up = np.array([0.0, 0.0, 1.0])
        length = float(np.linalg.norm(b - a)) + 2 * o.overlap_m  # no cracks at bends
        base = a - fwd * o.overlap_m + up * o.road_height_m
        road_size = (length, 2 * o.half_width_m)
        road_origin = base - left * o.half_width_m
        planes.append(Plane(road_origin, fwd, left, road_size,
                            _anchored(road_tex, road_size, o.texel_m,
                                      partial(_ground_xy, road_origin, fwd, left)),
                            tile_m=o.road_tile_m))
        wall = (length, o.facade_height_m)
        for side, tex in ((1.0, left_tex), (-1.0, right_tex)):
            origin = base + side * left * o.half_width_m
            if _blocks_the_path(origin, fwd, length, s0, tree, dist_sub, o):
                continue  # an intersection: another part of the route drives through here
            planes.append(Plane(origin, fwd, up, wall,
                                _anchored(tex, wall, o.texel_m,
                                          partial(_along_path, float(s0 - o.overlap_m))),
                                tile_m=4.0))
    return planes


def _blocks_the_path(origin: Array, fwd: Array, length: float, s0: float, tree: cKDTree,
                     dist: Array, o: StreetOptions) -> bool:
    """Tell whether a facade piece stands in the corridor of another part of the route."""
    a = np.arange(0.0, length + 1e-9, 1.0)
    pts = origin[None, :2] + a[:, None] * fwd[None, :2]
    clear = o.half_width_m - 1.0
    for hits in tree.query_ball_point(pts, clear):
        for i in hits:
            if abs(dist[i] - s0) > o.segment_m + 2.0 * o.half_width_m:
                return True
    return False


def _ground_xy(origin: Array, u: Array, v: Array, a: Array, b: Array) -> tuple[Array, Array]:
    """World (x, y) [m] of plane coordinates (a, b) of a ground plane."""
    return origin[0] + a * u[0] + b * v[0], origin[1] + a * u[1] + b * v[1]


def _along_path(s_start: float, a: Array, b: Array) -> tuple[Array, Array]:
    """(Arc length along the path, height) [m] of facade plane coordinates (a, b)."""
    return s_start + a, b


def _anchored(tex: Image, size_m: tuple[float, float], texel_m: float,
              coords: Callable[[Array, Array], tuple[Array, Array]]) -> Image:
    """
    Texture a plane of ``size_m`` from ``tex`` repeated over surface coordinates [m].

    ``coords(a, b)`` maps plane coordinates (a along u, b along v) [m] to the surface
    coordinates that pick the texel (so adjacent planes sharing a surface match).
    """
    w = max(1, round(size_m[0] / texel_m))
    h = max(1, round(size_m[1] / texel_m))
    ga, gb = np.meshgrid((np.arange(w) + 0.5) * texel_m, (np.arange(h) + 0.5) * texel_m)
    x, y = coords(ga, gb)
    th, tw = tex.shape[:2]
    mx = np.mod(np.asarray(x) / texel_m, tw).astype(np.float32)
    my = np.mod(np.asarray(y) / texel_m, th).astype(np.float32)
    return np.asarray(cv2.remap(tex, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP),
                      dtype=np.uint8)


@dataclass
class RoomOptions:
    """A box room around a path (walls, floor, ceiling), W z up."""

    margin_m: float = 2.5  # walls this far outside the path's horizontal extent [m]
    floor_below_m: float = 1.0  # floor this far below the path's lowest point [m]
    ceiling_above_m: float = 1.5  # ceiling this far above its highest point [m]
    texel_m: float = 0.01  # texture density [m per texel]
    tile_m: float = 0.5  # tile edge (the camera flies close to the walls) [m]


def room_world(path: Trajectory, options: RoomOptions | None = None,
               photos: Sequence[Image] = ()) -> list[Plane]:
    """Walls, floor and ceiling of a box around the positions of ``path`` (z up)."""
    o = options or RoomOptions()
    lo = path.p.min(axis=0) - np.array([o.margin_m, o.margin_m, o.floor_below_m])
    hi = path.p.max(axis=0) + np.array([o.margin_m, o.margin_m, o.ceiling_above_m])
    size = hi - lo
    textures = list(photos) or [procedural_texture(i + 20, (256, 256)) for i in range(6)]
    ex, ey, ez = np.eye(3)
    faces = [  # origin, u, v, (size along u, size along v)
        (lo, ex, ey, (size[0], size[1])),  # floor
        (np.array([lo[0], lo[1], hi[2]]), ex, ey, (size[0], size[1])),  # ceiling
        (lo, ex, ez, (size[0], size[2])),  # wall y = lo
        (np.array([lo[0], hi[1], lo[2]]), ex, ez, (size[0], size[2])),  # wall y = hi
        (lo, ey, ez, (size[1], size[2])),  # wall x = lo
        (np.array([hi[0], lo[1], lo[2]]), ey, ez, (size[1], size[2])),  # wall x = hi
    ]
    planes = []
    for k, (origin, u, v, sz) in enumerate(faces):
        tex = tiled_texture(textures[k % len(textures)], sz, o.texel_m)
        planes.append(Plane(np.asarray(origin, dtype=np.float64), u, v, sz, tex, tile_m=o.tile_m))
    return planes


def _at(p: Array, dist: Array, s: float) -> Array:
    i = int(np.clip(np.searchsorted(dist, s) - 1, 0, len(p) - 2))
    span = dist[i + 1] - dist[i]
    alpha = 0.0 if span <= 0 else (s - dist[i]) / span
    return np.asarray(p[i] + alpha * (p[i + 1] - p[i]), dtype=np.float64)


def planes_near(planes: list[Plane], p_W: Array, radius_m: float) -> list[Plane]:
    """Return the planes with a point within ``radius_m`` of ``p_W`` (cheap culling)."""
    out = []
    for pl in planes:
        c = pl.point(pl.size[0] / 2, pl.size[1] / 2)
        half = 0.5 * float(np.hypot(*pl.size))
        if float(np.linalg.norm(c - p_W)) - half <= radius_m:
            out.append(pl)
    return out
