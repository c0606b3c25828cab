"""What the simulated sensors see: the world JSON (``pvi.sim.world``) plus moving agents, as
flat ground polygons and solid convex prisms in the world frame.

* ground layers, drawn in this order (later ones on top): carriageway, parking, side street,
  crosswalk zebra stripes, lane / centre markings (0.12 m strips), sidewalks and plazas (raised to
  the kerb height);
* kerb faces: vertical quads from the road up to the kerb height along each kerb polyline;
* solids, each a convex prism (footprint polygon, base and top height): building pieces (the
  footprint of a curved block is split into its convex quads), parked cars, bins, barriers, cones
  (boxes), poles, bollards and pedestrians (octagonal prisms standing for cylinders), trees (trunk
  plus crown), bicyclists and moving vehicles (boxes).

Colours (RGB) are flat per material; agents have distinctive class colours that nothing static
uses (``CLASS_COLOURS``: pedestrians magenta, bicyclists cyan, moving vehicles blue), so a test can
find an agent in an image by its hue.  Lidar intensities (0..255) are per material
(``INTENSITY``: road paint and traffic cones are retro-reflective and bright, asphalt dark).
What is NOT modelled: textures, lights and shadows, transparency, wheels, limbs, vegetation shape
(a tree is two prisms), the ego vehicle itself.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

SKY = (165, 200, 235)
FAR_GROUND = (105, 115, 90)  # beyond the modelled street
GROUND_COLOURS = {"carriageway": (85, 85, 90), "parking": (100, 100, 104), "side_street": (85, 85, 90),
                  "crosswalk": (85, 85, 90), "stripe": (235, 235, 230), "marking": (225, 225, 220),
                  "sidewalk": (165, 160, 150), "plaza": (180, 170, 150)}
GROUND_ORDER = ("carriageway", "parking", "side_street", "crosswalk", "stripe", "marking", "sidewalk", "plaza")
KERB_COLOUR = (200, 198, 190)
CLASS_COLOURS = {"ped": (230, 40, 200), "bike": (30, 220, 230), "vehicle": (40, 80, 230)}
OBJECT_COLOURS = {"pole": (70, 70, 75), "bin": (40, 80, 50), "bollard": (110, 110, 110), "trunk": (90, 70, 50),
                  "crown": (60, 110, 50), "barrier": (230, 120, 30), "trafficcone": (250, 110, 20)}
BUILDING_PALETTE = ((150, 110, 90), (185, 160, 130), (120, 120, 130), (170, 150, 140), (140, 100, 80))
CAR_PALETTE = ((60, 60, 65), (180, 180, 185), (120, 30, 30), (30, 50, 60), (220, 220, 220), (90, 90, 80))
# lidar intensity by material (0..255, Velodyne-like scale)
INTENSITY = {"far_ground": 15.0, "carriageway": 10.0, "parking": 12.0, "side_street": 10.0, "crosswalk": 10.0,
             "stripe": 120.0, "marking": 120.0, "sidewalk": 25.0, "plaza": 28.0, "kerb": 30.0,
             "building": 40.0, "parked_car": 60.0, "pole": 50.0, "bin": 35.0, "bollard": 45.0, "trunk": 20.0,
             "crown": 18.0, "barrier": 100.0, "trafficcone": 150.0, "ped": 35.0, "bike": 45.0, "vehicle": 60.0}
MARKING_WIDTH_M = 0.12
OCTAGON = 8  # sides of the prisms that stand for cylinders
CYLINDER_KINDS = ("pole", "bollard")
TRUNK_HEIGHT_FRAC, TRUNK_RADIUS_M, CROWN_RADIUS_M = 0.35, 0.15, 1.5  # a tree: trunk, then crown


@dataclass(frozen=True)
class Prism:
    """A solid convex prism: counter-clockwise footprint (K, 2), base z0 and top z1 (world)."""

    footprint: np.ndarray
    z0: float
    z1: float
    colour: tuple[int, int, int]
    material: str


@dataclass(frozen=True)
class Scene:
    ground: list[tuple[str, np.ndarray]]  # (material, (N, 3) polygon), in drawing order
    kerbs: list[np.ndarray]  # (4, 3) vertical quads
    prisms: list[Prism]  # static solids (the renderers cache per-list work on them)
    raised: list[np.ndarray] = field(default_factory=list)  # (N, 2) raised surface polygons
    raised_z: float = 0.0
    agents: list[Prism] = field(default_factory=list)  # moving solids of this instant

    @property
    def solids(self) -> list[Prism]:
        return self.prisms + self.agents


def _ccw(poly: np.ndarray) -> np.ndarray:
    x, y = poly[:, 0], poly[:, 1]
    area = 0.5 * np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y)
    return poly if area >= 0 else poly[::-1]


def rectangle(center: np.ndarray, length: float, width: float, yaw: float) -> np.ndarray:
    """(4, 2) CCW footprint of a box: ``length`` along heading ``yaw``, ``width`` across."""
    c, s = np.cos(yaw), np.sin(yaw)
    hl, hw = length / 2.0, width / 2.0
    local = np.array([[hl, hw], [-hl, hw], [-hl, -hw], [hl, -hw]])
    return _ccw(np.asarray(center[:2]) + local @ np.array([[c, s], [-s, c]]))


def octagon(center: np.ndarray, radius: float) -> np.ndarray:
    a = np.arange(OCTAGON) * 2.0 * np.pi / OCTAGON
    return np.asarray(center[:2]) + radius * np.column_stack([np.cos(a), np.sin(a)])


def _strips(polyline: np.ndarray, width: float) -> list[np.ndarray]:
    """Ground quads (4, 3) of a painted line along ``polyline`` (N, 3)."""
    out = []
    for a, b in zip(polyline[:-1], polyline[1:]):
        d = b[:2] - a[:2]
        n = np.array([-d[1], d[0]]) / max(np.linalg.norm(d), 1e-9) * width / 2.0
        quad = np.array([[*(a[:2] + n), a[2]], [*(b[:2] + n), b[2]], [*(b[:2] - n), b[2]], [*(a[:2] - n), a[2]]])
        out.append(quad)
    return out


def _footprint_quads(poly: np.ndarray) -> list[np.ndarray]:
    """Convex quads of a world-JSON rectangle polygon (first half along one edge, second half back
    along the other): a straight block is one quad, a curved one a strip of quads."""
    n = len(poly) // 2
    if n <= 2:
        return [_ccw(poly[:, :2])]
    a, b = poly[:n, :2], poly[n:, :2][::-1]
    return [_ccw(np.array([a[i], a[i + 1], b[i + 1], b[i]])) for i in range(n - 1)]


def scene_from_world(world: dict[str, Any]) -> Scene:
    """The static scene of a world JSON (schema ``pvi-sim-world/1``)."""
    layers: dict[str, list[np.ndarray]] = {k: [] for k in GROUND_ORDER}
    raised = []
    for s in world["surfaces"]:
        poly = np.asarray(s["polygon"], dtype=np.float64)
        layers[s["type"]].append(poly)
        if s["height_m"] > 0:
            raised.append(poly[:, :2])
    for cw in world["crosswalks"]:
        layers["stripe"].extend(np.asarray(st, dtype=np.float64) for st in cw["stripes"])
    for m in world["markings"]:
        layers["marking"].extend(_strips(np.asarray(m["polyline"], dtype=np.float64), MARKING_WIDTH_M))
    ground = [(k, p) for k in GROUND_ORDER for p in layers[k]]
    kh = float(world["kerb_height_m"])
    kerbs = []
    for k in world["kerbs"]:
        line = np.asarray(k["polyline"], dtype=np.float64)
        for a, b in zip(line[:-1], line[1:]):
            kerbs.append(np.array([[a[0], a[1], 0.0], [b[0], b[1], 0.0], [b[0], b[1], kh], [a[0], a[1], kh]]))
    prisms: list[Prism] = []
    for i, bld in enumerate(world["buildings"]):
        fp = np.asarray(bld["footprint"], dtype=np.float64)
        z0 = float(bld["base_z"])
        colour = BUILDING_PALETTE[i % len(BUILDING_PALETTE)]
        prisms.extend(Prism(q, z0, z0 + float(bld["height_m"]), colour, "building") for q in _footprint_quads(fp))
    for obj in world["objects"]:
        prisms.extend(object_prisms(obj))
    return Scene(ground=ground, kerbs=kerbs, prisms=prisms, raised=raised, raised_z=kh)


def object_prisms(obj: dict[str, Any]) -> list[Prism]:
    """The prisms of one world-JSON object (box centre, size [w, l, h], yaw)."""
    c = np.asarray(obj["center"], dtype=np.float64)
    w, length, h = (float(v) for v in obj["size"])
    z0, z1 = c[2] - h / 2.0, c[2] + h / 2.0
    kind = obj["kind"]
    if kind == "parked_car":
        return [Prism(rectangle(c, length, w, obj["yaw"]), z0, z1, CAR_PALETTE[obj["id"] % len(CAR_PALETTE)], kind)]
    if kind == "tree":
        zt = z0 + TRUNK_HEIGHT_FRAC * h
        return [Prism(octagon(c, TRUNK_RADIUS_M), z0, zt, OBJECT_COLOURS["trunk"], "trunk"),
                Prism(octagon(c, CROWN_RADIUS_M), zt, z1, OBJECT_COLOURS["crown"], "crown")]
    if kind in CYLINDER_KINDS:
        return [Prism(octagon(c, max(w, length) / 2.0), z0, z1, OBJECT_COLOURS[kind], kind)]
    return [Prism(rectangle(c, length, w, obj["yaw"]), z0, z1, OBJECT_COLOURS[kind], kind)]


def agent_prism(cls: str, center: np.ndarray, size: np.ndarray, yaw: float) -> Prism:
    """The prism of one moving agent: a pedestrian is an octagon of its box's larger half extent,
    bicyclists and vehicles are their boxes (``size`` = [w, l, h], ``center`` the box centre)."""
    w, length, h = (float(v) for v in size)
    z0, z1 = float(center[2]) - h / 2.0, float(center[2]) + h / 2.0
    fp = octagon(center, max(w, length) / 2.0) if cls == "ped" else rectangle(center, length, w, yaw)
    return Prism(fp, z0, z1, CLASS_COLOURS[cls], cls)


def with_agents(scene: Scene, cls: list[str], center: np.ndarray, size: np.ndarray, yaw: np.ndarray) -> Scene:
    """``scene`` plus agents of classes ``cls`` (ped | bike | vehicle) at box centres ``center``
    (N, 3), sizes (N, 3) [w, l, h] and headings ``yaw`` (N,) in the world frame."""
    extra = [agent_prism(c, np.asarray(p), np.asarray(s), float(y)) for c, p, s, y in zip(cls, center, size, yaw)]
    return replace(scene, agents=scene.agents + extra)
