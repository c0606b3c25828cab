"""Pinhole camera rendering of a ``Scene`` with OpenCV polygon fills (a SYNTHETIC, flat-shaded image).

Pipeline per image: sky colour; a far ground plane; the ground layers in their fixed order
(``pvi.sim.scene.GROUND_ORDER``); then every visible face of the solids and the kerb faces,
painter's order (far to near by the distance of the face centre).  Large faces are cut into tiles
of at most ``tile_m`` so that the painter's order holds between long facades and what stands in
front of them (tiles are up to 4x taller than wide).  Polygons are clipped in the camera frame against the near plane ``z >= near_m``
and four side planes a little outside the field of view (Sutherland-Hodgman), so a polygon partly
behind the camera is cut, never dropped or mirrored, and the projected coordinates stay bounded.
Faces: back faces culled, colour = material colour x (``AMBIENT`` + (1 - ``AMBIENT``) x max(0, n.l))
for a fixed light direction.  Optional pixel noise: uniform, the same for the three channels, of
standard deviation about ``noise_sigma``.  The faces of the static solids are built once per scene
(``_static_faces``) and culled per frame (back faces, range); only the agents' are rebuilt.

Known departures from a real camera: no lens distortion, blur, exposure, shadows or textures;
the painter's order can be wrong for faces that interpenetrate (none do in the simulated worlds).
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import cv2
import numpy as np

from pvi.sim.rig import Camera, transform
from pvi.sim.scene import FAR_GROUND, GROUND_COLOURS, KERB_COLOUR, SKY, Prism, Scene

AMBIENT = 0.55
LIGHT = np.array([0.35, 0.25, 0.90]) / np.linalg.norm([0.35, 0.25, 0.90])  # towards the sun, world frame
FAR_GROUND_HALF_M = 400.0  # half size of the far ground square around the camera
SIDE_MARGIN = 1.5  # side clipping planes at this factor of the half field of view (tangent)
SUBPIXEL_BITS = 4
TILE_HEIGHT_FACTOR = 4.0  # cv2.fillPoly fixed-point shift


def _clip(poly: np.ndarray, planes: np.ndarray) -> np.ndarray:
    """Sutherland-Hodgman clip of a camera-frame polygon (N, 3) by planes (P, 4): keep a.p + b >= 0."""
    out = poly
    for pl in planes:
        if len(out) == 0:
            break
        d = out @ pl[:3] + pl[3]
        inside = d >= 0
        if inside.all():
            continue
        # vertex i is kept if inside, followed by the crossing of edge i -> i+1 where it crosses
        nxt = np.roll(np.arange(len(out)), -1)
        cross = inside != inside[nxt]
        with np.errstate(divide="ignore", invalid="ignore"):  # (t is only used where an edge crosses)
            t = d / (d - d[nxt])
            slots = np.stack([out, out + t[:, None] * (out[nxt] - out)], axis=1)  # (N, 2, 3)
        out = slots[np.column_stack([inside, cross])].reshape(-1, 3)
    return out


def _planes(cam: Camera, near_m: float) -> np.ndarray:
    """(5, 4) clipping planes in the camera frame: near, left, right, top, bottom (widened)."""
    k = cam.intrinsic
    tx = SIDE_MARGIN * max(k[0, 2], cam.width - 1 - k[0, 2]) / k[0, 0]  # |x / z| limit
    ty = SIDE_MARGIN * max(k[1, 2], cam.height - 1 - k[1, 2]) / k[1, 1]
    return np.array([[0, 0, 1, -near_m], [1, 0, tx, 0], [-1, 0, tx, 0], [0, 1, ty, 0], [0, -1, ty, 0]], float)


def _tiles(a: np.ndarray, b: np.ndarray, z0: float, z1: float, tile_m: float) -> np.ndarray:
    """(T, 4, 3) vertical wall quads from a to b (xy), z0..z1, cut into tiles of at most ``tile_m``
    wide and ``TILE_HEIGHT_FACTOR * tile_m`` high (a tall tile only looks farther than it is)."""
    n_s = max(1, int(np.ceil(np.linalg.norm(b - a) / tile_m)))
    n_z = max(1, int(np.ceil((z1 - z0) / (TILE_HEIGHT_FACTOR * tile_m))))
    s = np.linspace(0.0, 1.0, n_s + 1)
    xy = a[None, :] + s[:, None] * (b - a)[None, :]  # (n_s + 1, 2)
    z = np.linspace(z0, z1, n_z + 1)
    i, j = np.meshgrid(np.arange(n_s), np.arange(n_z), indexing="ij")
    i, j = i.ravel(), j.ravel()
    corners = [(i, j), (i + 1, j), (i + 1, j + 1), (i, j + 1)]
    return np.stack([np.column_stack([xy[ci], z[cj]]) for ci, cj in corners], axis=1)


def _shade(colour: tuple[int, int, int], normal: np.ndarray) -> np.ndarray:
    f = AMBIENT + (1.0 - AMBIENT) * max(0.0, float(normal @ LIGHT))
    return np.round(np.asarray(colour, dtype=np.float64) * f)


def _fan_quads(poly: np.ndarray) -> np.ndarray:
    """(Q, 4, 3) quads covering a convex polygon (N, 3) (a fan from vertex 0; N even or padded)."""
    n = len(poly)
    idx = [[0, k, min(k + 1, n - 1), min(k + 2, n - 1)] for k in range(1, n - 1, 2)]
    return poly[np.array(idx)]


@dataclass(frozen=True)
class _Faces:
    """Every candidate face of a set of prisms and kerbs: quads (F, 4, 3) world, colours (F, 3),
    outward normals (F, 3) (0 for double-sided kerb faces) and a point of each face's plane."""

    quads: np.ndarray
    colours: np.ndarray
    normals: np.ndarray
    anchor: np.ndarray


def _wall_quads(a: np.ndarray, b: np.ndarray, z0: float, z1: float) -> np.ndarray:
    """(E, 4, 3) one-tile walls from a to b (E, 2): ``_tiles`` of edges that need no cutting, for
    many edges at once (the same corner arithmetic)."""
    x1 = a + 1.0 * (b - a)  # as _tiles' a + s (b - a) at s = 1
    lo, hi = np.full((len(a), 1), float(z0)), np.full((len(a), 1), float(z1))
    return np.stack([np.hstack([a, lo]), np.hstack([x1, lo]), np.hstack([x1, hi]), np.hstack([a, hi])], axis=1)


def _faces(prisms: list[Prism], kerbs: list[np.ndarray], tile_m: float) -> _Faces:
    quads, colours, normals = [], [], []

    def add(q: np.ndarray, colour: np.ndarray, normal: np.ndarray) -> None:
        quads.append(q)
        colours.append(np.broadcast_to(colour, (len(q), 3)))
        normals.append(np.broadcast_to(normal, (len(q), 3)))

    up = np.array([0.0, 0.0, 1.0])
    one_tile_high = lambda z0, z1: max(1, int(np.ceil((z1 - z0) / (TILE_HEIGHT_FACTOR * tile_m)))) == 1  # noqa: E731
    for p in prisms:
        fp = p.footprint
        add(_fan_quads(np.column_stack([fp, np.full(len(fp), p.z1)])), _shade(p.colour, up), up)
        nxt = np.roll(fp, -1, axis=0)
        lengths = [np.linalg.norm(b - a) for a, b in zip(fp, nxt)]
        if one_tile_high(p.z0, p.z1) and all(max(1, int(np.ceil(n / tile_m))) == 1 for n in lengths):
            walls = _wall_quads(fp, nxt, p.z0, p.z1)  # (K, 4, 3): small prisms (agents, poles, bins)
            for k, (a, b) in enumerate(zip(fp, nxt)):
                e = b - a
                n = np.array([e[1], -e[0], 0.0]) / max(np.hypot(*e), 1e-12)
                add(walls[k:k + 1], _shade(p.colour, n), n)
            continue
        for a, b in zip(fp, nxt):
            e = b - a
            n = np.array([e[1], -e[0], 0.0]) / max(np.hypot(*e), 1e-12)  # outward for a CCW footprint
            add(_tiles(a, b, p.z0, p.z1, tile_m), _shade(p.colour, n), n)
    for q in kerbs:
        add(_tiles(q[0, :2], q[1, :2], q[0, 2], q[2, 2], tile_m), _shade(KERB_COLOUR, np.zeros(3)), np.zeros(3))
    if not quads:
        z = np.zeros((0, 3))
        return _Faces(np.zeros((0, 4, 3)), z, z, z)
    qs = np.concatenate(quads)
    return _Faces(qs, np.concatenate(colours).astype(int), np.concatenate(normals), qs[:, 0])


_STATIC_CACHE: dict[str, Any] = {}  # the static faces of the last scene (one sequence renders many frames)


def _static_faces(scene: Scene, tile_m: float) -> _Faces:
    key = (id(scene.prisms), id(scene.kerbs), len(scene.prisms), len(scene.kerbs), tile_m)
    if _STATIC_CACHE.get("key") != key:
        _STATIC_CACHE.update(key=key, refs=(scene.prisms, scene.kerbs),  # refs keep the ids alive
                             faces=_faces(scene.prisms, scene.kerbs, tile_m))
    return _STATIC_CACHE["faces"]


@lru_cache(maxsize=4)
def _sky(height: int, width: int) -> np.ndarray:
    """An (H, W, 3) image of the sky colour (copied per frame: cheaper than filling it)."""
    img = np.empty((height, width, 3), np.uint8)
    img[:] = SKY
    img.flags.writeable = False
    return img


def render_camera(scene: Scene, ego_pose: np.ndarray, cam: Camera, *, near_m: float = 0.1, tile_m: float = 3.0,
                  max_range_m: float = 150.0, noise_sigma: float = 0.0,
                  rng: np.random.Generator | None = None) -> np.ndarray:
    """(H, W, 3) uint8 RGB image of ``scene`` from ``cam`` on a vehicle at ``ego_pose`` (4, 4,
    vehicle -> world).  Solids farther than ``max_range_m`` are not drawn; ground layers always are."""
    cam_to_world = ego_pose @ cam.extrinsic
    world_to_cam = np.linalg.inv(cam_to_world)
    eye = cam_to_world[:3, 3]
    planes = _planes(cam, near_m)
    img = _sky(cam.height, cam.width).copy()
    scale = float(1 << SUBPIXEL_BITS)

    def fill(poly_world: np.ndarray, colour: tuple[int, int, int]) -> None:
        pc = _clip(transform(world_to_cam, poly_world), planes)
        if len(pc) < 3:
            return
        uv = cam.project(pc)
        cv2.fillPoly(img, [np.round(uv * scale).astype(np.int32)], colour, lineType=cv2.LINE_8,
                     shift=SUBPIXEL_BITS)

    h = FAR_GROUND_HALF_M
    fill(np.array([[eye[0] - h, eye[1] - h, 0], [eye[0] + h, eye[1] - h, 0], [eye[0] + h, eye[1] + h, 0],
                   [eye[0] - h, eye[1] + h, 0]], float), FAR_GROUND)
    for material, poly in scene.ground:
        fill(poly, GROUND_COLOURS[material])
    static, moving = _static_faces(scene, tile_m), _faces(scene.agents, [], tile_m)
    quads = np.concatenate([static.quads, moving.quads])  # (F, 4, 3) world
    colours = np.concatenate([static.colours, moving.colours])
    normals = np.concatenate([static.normals, moving.normals])
    anchor = np.concatenate([static.anchor, moving.anchor])
    centre = quads.mean(axis=1)
    dist = np.linalg.norm(centre - eye, axis=1)
    facing = np.einsum("ij,ij->i", normals, eye - anchor) > 0
    keep = (facing | ~normals.any(axis=1)) & (dist <= max_range_m)
    quads, colours, dist = quads[keep], colours[keep], dist[keep]
    if len(quads):
        qc = transform(world_to_cam, quads)
        side = qc @ planes[:, :3].T + planes[:, 3]  # (F, 4, P)
        culled = (side < 0).all(axis=1).any(axis=1)  # wholly outside one plane
        inside = (side >= 0).all(axis=(1, 2))
        # the faces wholly inside every plane are projected at once (the same numbers as one by one)
        px = np.zeros((len(qc), 4, 2), np.int32)
        px[inside] = np.round(cam.project(qc[inside]) * scale).astype(np.int32)
        rgb = colours.tolist()
        for k in np.argsort(-dist, kind="stable").tolist():
            if culled[k]:
                continue
            if inside[k]:
                poly = px[k]
            else:
                pc = _clip(qc[k], planes)
                if len(pc) < 3:
                    continue
                poly = np.round(cam.project(pc) * scale).astype(np.int32)
            cv2.fillPoly(img, [poly], rgb[k], lineType=cv2.LINE_8, shift=SUBPIXEL_BITS)
    if noise_sigma > 0:
        if rng is None:
            raise ValueError("render_camera: noise_sigma > 0 needs an rng")
        # uniform luminance noise of std ~ noise_sigma (one draw per pixel, all channels: cheap)
        a = max(1, int(round(noise_sigma * np.sqrt(3.0))))
        u = rng.integers(0, 2 * a + 1, size=(cam.height, cam.width), dtype=np.uint8)
        level = np.full_like(u, a)
        plus = cv2.cvtColor(cv2.subtract(u, level), cv2.COLOR_GRAY2RGB)  # saturating uint8 arithmetic
        minus = cv2.cvtColor(cv2.subtract(level, u), cv2.COLOR_GRAY2RGB)
        cv2.add(img, plus, dst=img)
        cv2.subtract(img, minus, dst=img)
    return img


def encode_jpeg(rgb: np.ndarray, quality: int) -> bytes:
    """JPEG bytes of an RGB image (cv2, deterministic for given pixels and quality)."""
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise RuntimeError("cv2.imencode failed")
    return buf.tobytes()
