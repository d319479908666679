"""Synthetic LiDAR scenes written in the KITTI object format (velodyne/, label_2/, calib/).

A 64-beam spinning LiDAR with HDL-64E geometry (two blocks of 32 lasers, +2 to -8.33 and -8.83 to -24.9
degrees; mounted 1.73 m above the road; 0.14 degree azimuth step over the front half-turn) is ray-cast against a
street: a gently sloped road, kerbs and sidewalks, building walls with pillars, steps and bays, poles, trees,
bushes, hedges, low walls, fences, grass verges, street furniture (bins, cabinets, benches, bus shelters) and
unlabelled car-sized boxes (skips, containers, trailers, kiosks), parked rows and traffic of cars built from a
rounded body inside the label box, plates and lamps, a tapered cabin of mostly transparent glass and four wheels
(rays pass under the body between the wheels), vans, pedestrians and cyclists.
Foliage is porous: a ray may pass through it or stop anywhere inside it, so it returns a volume of scattered
points, not a surface. Range noise, dropout (more at range and on glass) and intensity per material follow.
Each laser's elevation is off its nominal angle by a residual calibration error (0.2 degrees, per frame).
Occlusion comes from the casting itself: the share of an object's rays that reach it first; truncation
from its projection into image 2 with the real KITTI calibration of the 2011_09_26 drive.

Everything is vectorised over rays; each box is tested only against the azimuth columns it spans.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from tadp.core.kitti import (Calibration, KittiObject, boxes_2d_from_lidar, camera_to_lidar_boxes,
                                lidar_to_camera_boxes, write_labels)

__all__ = ["SYNTH_VERSION", "KITTI_CALIBRATION", "generate_frame", "write_dataset", "dataset_marker", "is_current",
           "SceneObject"]

# Raised whenever generated frames change; what the generator models: docs/training.md (its history: git log).
SYNTH_VERSION = "6"
SENSOR_HEIGHT = 1.73
MAX_RANGE = 120.0

# The 2011_09_26 calibration (KITTI raw data), shared by most object-benchmark frames.
KITTI_CALIBRATION = Calibration(
    P2=np.array([[721.5377, 0.0, 609.5593, 44.85728], [0.0, 721.5377, 172.854, 0.2163791],
                 [0.0, 0.0, 1.0, 0.002745884]]),
    R0_rect=np.array([[0.9999239, 0.00983776, -0.007445048], [-0.009869795, 0.9999421, -0.004278459],
                      [0.007402527, 0.004351614, 0.9999631]]),
    Tr_velo_to_cam=np.array([[0.007533745, -0.9999714, -0.000616602, -0.004069766],
                             [0.01480249, 0.0007280733, -0.9998902, -0.07631618],
                             [0.9998621, 0.00752379, 0.01480755, -0.2717806]]),
)

ELEVATIONS = np.radians(np.concatenate([np.linspace(2.0, -8.33, 32), np.linspace(-8.83, -24.9, 32)]))
# Measured with ``tadp scan-stats`` against the real frames: 0.08 degrees (the sensor's finest setting) gave 34k
# FOV points per frame against the real 19k and 1.5-2.4x the real points per car at every range; 0.14 gives 19k.
AZIMUTH_STEP = math.radians(0.14)
AZIMUTHS = np.arange(-math.pi / 2, math.pi / 2, AZIMUTH_STEP)
# A point is placed along its laser's nominal direction, while the laser itself points off it by a residual of
# the sensor's calibration: per laser and frame, normal with this deviation. Measured with ``tadp scan-stats``
# on 200 frames: car bottoms above the lowest point near them +0.04 m with none, +0.07 at 0.1 degrees, +0.09 at
# 0.2 (real frames +0.12), and the share of a car's points within 0.1 m of its box bottom 0.09 / 0.08 / 0.07
# (real 0.07).
BEAM_ELEVATION_ERROR = math.radians(0.2)


@dataclass
class SceneObject:
    """A labelled object: its label box (LiDAR frame, ``x, y, z, l, w, h, yaw``) and the primitive boxes it is
    built from (each ``[x, y, z, l, w, h, yaw, reflectance, glass, porosity]``, see :func:`primitive`)."""

    kind: str  # Car, Van, Pedestrian, Cyclist, or clutter
    box: np.ndarray
    parts: list = field(default_factory=list)


def primitive(x, y, z, l, w, h, yaw, reflectance, glass=0.0, porosity=0.0) -> np.ndarray:
    """One ray-cast box: centre ``x, y, z``, size ``l, w, h``, heading ``yaw`` (LiDAR frame), the reflectance it
    returns, ``glass`` (extra dropout of its returns) and ``porosity`` in [0, 1]: ``0.6 * porosity`` of the rays
    pass through it untouched and, for a ray it stops, the return lies up to ``porosity`` of the chord inside it
    (:func:`_porous`)."""
    return np.array([x, y, z, l, w, h, yaw, reflectance, glass, porosity], dtype=np.float64)


def _car_parts(box: np.ndarray, rng: np.random.Generator, van: bool) -> list:
    """The primitives of a car or van inside its label box ``box`` (LiDAR frame ``x, y, z, l, w, h, yaw``).

    Built the way a 64-beam scan sees a real car (version 5, measured with ``tadp scan-stats``' car-shape rows):
    a rounded body a few centimetres inside its label box (two crossed boxes chamfer each corner), mostly dark
    paint, retro-reflective plates and lamps front and back, wheels under it, and a cabin that tapers to a roof,
    its windows letting most rays through."""
    x, y, z, l, w, h, yaw = box
    bottom = z - h / 2
    c, s = math.cos(yaw), math.sin(yaw)
    # HDL-64E intensity on car paint is mostly near zero; a minority of light or metallic paints return more.
    paint = rng.uniform(0.0, 0.03) if rng.random() < 0.75 else rng.uniform(0.03, 0.5)

    def part(dx, dy, z0, z1, pl, pw, reflect, glass=0.0):
        return primitive(x + dx * c - dy * s, y + dx * s + dy * c, bottom + (z0 + z1) / 2, pl, pw, z1 - z0, yaw,
                         reflect, glass)

    clearance = rng.uniform(0.22, 0.32)
    wheel = rng.uniform(0.58, 0.68)
    body_top = h * (rng.uniform(0.7, 0.8) if van else rng.uniform(0.5, 0.6))
    body_l, body_w = l * rng.uniform(0.92, 0.97), w * rng.uniform(0.88, 0.95)
    chamfer = rng.uniform(0.12, 0.25)
    parts = [part(0, 0, clearance, body_top, body_l, body_w * (1 - chamfer), paint),
             part(0, 0, clearance, body_top, body_l * (1 - chamfer), body_w, paint)]
    # Plates and lamps sit 1 cm proud of the body's ends, so they are what the rays hit there.
    for end in (1, -1):
        face = end * (body_l / 2 + 0.005)
        plate_z = clearance + rng.uniform(0.1, 0.25)
        parts.append(part(face, 0, plate_z, plate_z + 0.12, 0.01, 0.52, rng.uniform(0.7, 0.99)))
        lamp_z = body_top - rng.uniform(0.08, 0.2)
        lamp_w = rng.uniform(0.25, 0.4)
        for side in (1, -1):
            parts.append(part(face, side * (body_w / 2 - 0.05 - lamp_w / 2), lamp_z - 0.2, lamp_z, 0.01, lamp_w,
                              rng.uniform(0.5, 0.99)))
    cabin_len = l * (rng.uniform(0.7, 0.85) if van else rng.uniform(0.45, 0.6))
    cabin_shift = -l * (0.05 if van else rng.uniform(0.0, 0.1))
    cabin_w = body_w * rng.uniform(0.85, 0.95)
    roof = h - rng.uniform(0.04, 0.07)
    waist = body_top + (roof - body_top) * 0.5
    glass_reflect = rng.uniform(0.03, 0.15)
    # Windows: a lower and a narrower, shorter upper half (the windscreen's and rear window's slope).
    parts.append(part(cabin_shift, 0, body_top, waist, cabin_len, cabin_w, glass_reflect, glass=0.8))
    parts.append(part(cabin_shift, 0, waist, roof, cabin_len * 0.8, cabin_w * 0.9, glass_reflect, glass=0.8))
    parts.append(part(cabin_shift, 0, roof, h, cabin_len * 0.75, cabin_w * 0.85, paint))
    for fx in (1, -1):
        for fy in (1, -1):
            parts.append(part(fx * (body_l / 2 - 0.15 - wheel / 2), fy * (body_w / 2 - 0.11), 0.0, wheel, wheel,
                              0.22, rng.uniform(0.02, 0.1)))
    return parts


def _person_parts(box: np.ndarray, rng: np.random.Generator) -> list:
    x, y, z, l, w, h, yaw = box
    bottom = z - h / 2
    reflect = rng.uniform(0.1, 0.5)
    legs = primitive(x, y, bottom + 0.45 * h / 2, l * 0.6, w * 0.8, 0.45 * h, yaw, reflect)
    torso = primitive(x, y, bottom + 0.45 * h + 0.4 * h / 2, l, w, 0.4 * h, yaw, reflect)
    head = primitive(x, y, bottom + 0.85 * h + 0.15 * h / 2, 0.22, 0.2, 0.15 * h, yaw, rng.uniform(0.1, 0.3))
    return [legs, torso, head]


def _cyclist_parts(box: np.ndarray, rng: np.random.Generator) -> list:
    x, y, z, l, w, h, yaw = box
    bottom = z - h / 2
    bike = primitive(x, y, bottom + 0.5, l, 0.12, 1.0, yaw, rng.uniform(0.2, 0.6))
    rider = primitive(x, y, bottom + 1.0 + (h - 1.0) / 2, 0.5, w, h - 1.0, yaw, rng.uniform(0.1, 0.5))
    return [bike, rider]


class _Street:
    """The layout: road axis, ground slope, kerb offsets."""

    def __init__(self, rng: np.random.Generator):
        self.heading = rng.uniform(-0.12, 0.12)
        self.offset = rng.uniform(-1.5, 1.5)  # road centre relative to the sensor, across the road
        self.half_width = rng.uniform(3.5, 7.5)
        self.sidewalk = rng.uniform(2.0, 4.5)
        self.kerb = rng.uniform(0.08, 0.16)
        self.slope = rng.normal(0, 0.015, 2)

    def ground_z(self, x, y):
        return -SENSOR_HEIGHT + self.slope[0] * x + self.slope[1] * y

    def to_world(self, along, across):
        """Street coordinates (along the road, across it from its centre) -> LiDAR x, y."""
        c, s = math.cos(self.heading), math.sin(self.heading)
        across = across + self.offset
        return along * c - across * s, along * s + across * c


def _free(candidate: np.ndarray, placed: list[np.ndarray], margin: float = 0.3) -> bool:
    for other in placed:
        if np.hypot(*(candidate[:2] - other[:2])) < (np.hypot(candidate[3], candidate[4]) + np.hypot(other[3], other[4])) / 2 + margin:
            return False
    return True


class _SceneBuilder:
    """One street's labelled objects and unlabelled primitives, placed part by part. The parts draw from one
    generator in a fixed order (:func:`_scene`), so a seed always gives the same scene
    (``tests/test_synth_scene.py``)."""

    def __init__(self, rng: np.random.Generator):
        self.rng = rng
        self.street = _Street(rng)
        self.objects: list[SceneObject] = []
        self.placed: list[np.ndarray] = []
        self.static: list[np.ndarray] = []  # clutter primitives, unlabelled
        self.negatives: list[int] = []  # which of them are hard negatives placed clear of every labelled object

    def add(self, kind, along, across, l, w, h, yaw) -> None:
        """A labelled object standing on the road (or the sidewalk) where it touches no other."""
        street, rng = self.street, self.rng
        x, y = street.to_world(along, across)
        z = street.ground_z(x, y) + h / 2
        if abs(across) > street.half_width:  # on the sidewalk
            z += street.kerb
        box = np.array([x, y, z, l, w, h, yaw + street.heading])
        if np.hypot(x, y) < 3.5 or not _free(box, self.placed):
            return
        self.placed.append(box)
        parts = (_car_parts(box, rng, kind == "Van") if kind in ("Car", "Van")
                 else _person_parts(box, rng) if kind == "Pedestrian" else _cyclist_parts(box, rng))
        self.objects.append(SceneObject(kind, box, parts))

    def car_size(self, van=False):
        rng = self.rng
        if van:
            return rng.normal(5.1, 0.3), rng.normal(1.95, 0.1), rng.normal(2.1, 0.15)
        return (np.clip(rng.normal(3.88, 0.43), 3.0, 5.2), np.clip(rng.normal(1.63, 0.10), 1.4, 1.95),
                np.clip(rng.normal(1.53, 0.14), 1.3, 1.9))

    def clutter(self, along, across, l, w, h, yaw, reflect, glass=0.0, porosity=0.0, lift=0.0, margin=0.3) -> None:
        """Place one primitive in street coordinates, standing on the road or the sidewalk, unless it would touch
        a labelled object (a hard negative must not hide inside a car's box)."""
        street = self.street
        x, y = street.to_world(along, across)
        z = street.ground_z(x, y) + (street.kerb if abs(across) > street.half_width else 0.0) + lift + h / 2
        part = primitive(x, y, z, l, w, h, yaw + street.heading, reflect, glass, porosity)
        if np.hypot(x, y) < 3.0 or not _free(part, self.placed, margin):
            return
        self.negatives.append(len(self.static))
        self.static.append(part)

    def parked_rows(self) -> None:
        """Parked rows along both kerbs, parallel or (sometimes) perpendicular, each as full as its street
        (5-75 % of its slots)."""
        street, rng = self.street, self.rng
        for side in (-1, 1):
            perpendicular = rng.random() < 0.2
            occupancy = rng.uniform(0.05, 0.75)
            along = rng.uniform(-5, 8)
            while along < 75:
                van = rng.random() < 0.08
                l, w, h = self.car_size(van)
                if rng.random() < occupancy:
                    across = side * (street.half_width - (l if perpendicular else w) / 2 - rng.uniform(0.1, 0.5))
                    yaw = ((math.pi / 2 if perpendicular else 0.0) + rng.normal(0, 0.06)
                           + (math.pi if rng.random() < 0.3 else 0))
                    self.add("Van" if van else "Car", along, across, l, w, h, yaw)
                along += (w if perpendicular else l) + rng.uniform(0.5, 6.0 if rng.random() < 0.7 else 15.0)

    def traffic(self) -> None:
        """Cars in two lanes each way; cars at any heading off the street (driveways, a car park, a crossing
        street); pedestrians on the sidewalks and cyclists at the kerbs."""
        street, rng = self.street, self.rng
        for _ in range(rng.integers(0, 5)):
            lane = rng.choice([-1, 1]) * rng.uniform(0.5, 0.75) * street.half_width
            l, w, h = self.car_size(rng.random() < 0.05)
            yaw = (0.0 if lane < 0 else math.pi) + rng.normal(0, 0.05)
            self.add("Car", rng.uniform(4, 72), lane, l, w, h, yaw)
        for _ in range(rng.integers(0, 4)):
            l, w, h = self.car_size()
            self.add("Car", rng.uniform(5, 65), rng.choice([-1, 1]) * rng.uniform(street.half_width + 1.5,
                                                                                  street.half_width + 14), l, w, h,
                     rng.uniform(-math.pi, math.pi))
        for _ in range(rng.integers(0, 6)):
            self.add("Pedestrian", rng.uniform(3, 50),
                     rng.choice([-1, 1]) * (street.half_width + rng.uniform(0.5, street.sidewalk)),
                     rng.uniform(0.5, 0.9), rng.uniform(0.45, 0.7), rng.uniform(1.5, 1.9),
                     rng.uniform(-math.pi, math.pi))
        for _ in range(rng.integers(0, 3)):
            self.add("Cyclist", rng.uniform(5, 50), rng.choice([-1, 1]) * (street.half_width - rng.uniform(0.4, 1.0)),
                     rng.uniform(1.5, 1.9), rng.uniform(0.5, 0.7), rng.uniform(1.6, 1.85), rng.choice([0.0, math.pi]))

    def boundary_run(self, side, along, length, depth, kind) -> None:
        """A hedge, low wall or fence along the back of the sidewalk, in pieces of 1.5-4 m."""
        rng = self.rng
        width, height = {"hedge": (rng.uniform(0.5, 1.4), rng.uniform(0.8, 2.0)),
                         "wall": (rng.uniform(0.2, 0.5), rng.uniform(0.4, 1.5)),
                         "fence": (rng.uniform(0.05, 0.15), rng.uniform(0.9, 2.0))}[kind]
        reflect = rng.uniform(0.08, 0.35) if kind == "hedge" else rng.uniform(0.15, 0.6)
        end = along + length
        while along < end:
            piece = min(rng.uniform(1.5, 4.0), end - along)
            h = max(height + (rng.normal(0, 0.12) if kind == "hedge" else 0.0), 0.3)
            porosity = (rng.uniform(0.5, 0.9) if kind == "hedge" else rng.uniform(0.5, 0.8) if kind == "fence"
                        else 0.0)
            self.clutter(along + piece / 2, side * (depth - width / 2), piece, width, h, rng.normal(0, 0.02), reflect,
                         porosity=porosity, margin=0.1)
            along += piece

    def sidewalk_and_verge(self, side) -> float:
        """The kerb's sidewalk and, sometimes, a grass verge behind it; returns the distance of its back edge
        from the street's centre line."""
        street, rng = self.street, self.rng
        across = side * (street.half_width + street.sidewalk / 2)
        x, y = street.to_world(40, across)
        z = street.ground_z(x, y) + street.kerb / 2
        self.static.append(primitive(x, y, z, 200, street.sidewalk, street.kerb, street.heading, 0.3))
        back = street.half_width + street.sidewalk
        if rng.random() < 0.4:  # a grass verge between the sidewalk and the buildings
            verge = rng.uniform(1.0, 5.0)
            x, y = street.to_world(40, side * (back + verge / 2))
            height = rng.uniform(0.05, 0.35)
            self.static.append(primitive(x, y, street.ground_z(x, y) + height / 2, 200, verge, height,
                                         street.heading, rng.uniform(0.2, 0.5), porosity=0.9))
        return back

    def facades(self, side, back) -> None:
        """Building walls with gaps, and pillars, steps, bays and porches in front of them: car-height edges near
        the ground."""
        street, rng = self.street, self.rng
        along = rng.uniform(-10, 5)
        while along < 90:
            length = rng.uniform(4, 30)
            if rng.random() < 0.8:
                depth_off = back + rng.uniform(0.2, 6)
                height = rng.uniform(2.5, 10)
                x, y = street.to_world(along + length / 2, side * depth_off)
                self.static.append(primitive(x, y, street.ground_z(x, y) + height / 2, length, 0.4, height,
                                             street.heading, rng.uniform(0.15, 0.5)))
                for _ in range(rng.integers(0, 5) if rng.random() < 0.6 else 0):
                    deep, long_ = rng.uniform(0.3, 1.5), rng.uniform(0.3, 4.0)
                    self.clutter(along + rng.uniform(0, length), side * (depth_off - 0.2 - deep / 2), long_, deep,
                                 rng.uniform(0.2, 3.5), 0.0, rng.uniform(0.1, 0.5), margin=0.1)
            along += length + rng.uniform(0, 8)

    def sidewalk_edge(self, side, back) -> None:
        """The sidewalk's back edge: open, or hedges, low walls and fences."""
        rng = self.rng
        along = rng.uniform(-5, 10)
        while along < 80:
            length = rng.uniform(3, 20)
            kind = rng.choice(["open", "hedge", "wall", "fence"], p=[0.35, 0.3, 0.2, 0.15])
            if kind != "open":
                self.boundary_run(side, along, length, back, kind)
            along += length + rng.uniform(0, 6)

    def poles_and_vegetation(self, side) -> None:
        """Poles along the kerb; trees (a trunk and a porous crown) and bushes (a few small porous boxes)."""
        street, rng = self.street, self.rng
        for along in np.arange(rng.uniform(0, 15), 80, rng.uniform(12, 30)):
            x, y = street.to_world(along, side * (street.half_width + 0.4))
            height = rng.uniform(3, 7)
            self.static.append(primitive(x, y, street.ground_z(x, y) + height / 2, 0.2, 0.2, height, 0,
                                         rng.uniform(0.3, 0.7)))
        for _ in range(rng.integers(0, 8)):
            along = rng.uniform(0, 70)
            x, y = street.to_world(along, side * (street.half_width + rng.uniform(0.8, street.sidewalk)))
            if rng.random() < 0.5:
                trunk = rng.uniform(0.2, 0.6)
                self.static.append(primitive(x, y, street.ground_z(x, y) + 1.25, trunk, trunk, 2.5, 0, 0.25))
                size = rng.uniform(2, 4)
                self.static.append(primitive(x, y, street.ground_z(x, y) + 2.5 + size / 2, size, size, size,
                                             rng.uniform(0, 1), rng.uniform(0.1, 0.4), 0.6, rng.uniform(0.5, 0.8)))
            else:
                for _ in range(rng.integers(2, 5)):
                    size = rng.uniform(0.5, 1.4)
                    self.static.append(primitive(x + rng.normal(0, 0.6), y + rng.normal(0, 0.6),
                                                 street.ground_z(x, y) + size / 2, size, size, size, rng.uniform(0, 1),
                                                 rng.uniform(0.1, 0.4), 0.4, rng.uniform(0.4, 0.8)))

    def street_furniture(self, side) -> None:
        """Bins, cabinets, benches and bus shelters on the sidewalk."""
        street, rng = self.street, self.rng
        for _ in range(rng.integers(0, 6)):
            along = rng.uniform(2, 60)
            across = side * (street.half_width + rng.uniform(0.3, max(street.sidewalk - 0.3, 0.4)))
            kind = rng.choice(["bin", "cabinet", "bench", "shelter"], p=[0.35, 0.3, 0.25, 0.1])
            if kind == "bin":
                self.clutter(along, across, rng.uniform(0.5, 0.8), rng.uniform(0.5, 0.8), rng.uniform(0.9, 1.3), 0.0,
                             rng.uniform(0.1, 0.6))
            elif kind == "cabinet":
                self.clutter(along, across, rng.uniform(0.6, 1.5), rng.uniform(0.3, 0.7), rng.uniform(1.0, 1.7), 0.0,
                             rng.uniform(0.2, 0.7))
            elif kind == "bench":
                length, reflect = rng.uniform(1.5, 2.5), rng.uniform(0.1, 0.5)
                self.clutter(along, across, length, 0.6, 0.08, 0.0, reflect, lift=0.42)
                self.clutter(along, across + side * 0.3, length, 0.08, 0.45, 0.0, reflect, lift=0.5, margin=0.0)
            else:  # bus shelter: a roof on glass walls
                length, deep, height = rng.uniform(3, 6), rng.uniform(1.3, 2.0), rng.uniform(2.3, 2.6)
                self.clutter(along, across, length, deep, 0.1, 0.0, rng.uniform(0.2, 0.5), lift=height)
                self.clutter(along, across + side * deep / 2, length, 0.05, height, 0.0, 0.1, glass=0.6, margin=0.0)
                for end in (-1, 1):
                    self.clutter(along + end * length / 2, across, 0.05, deep, height, 0.0, 0.1, glass=0.6,
                                 margin=0.0)

    def car_sized_negatives(self) -> None:
        """Car-sized boxes that are not cars: skips, containers, trailers (rays pass under them), kiosks; in the
        parked rows or off the street at any heading."""
        street, rng = self.street, self.rng
        for _ in range(rng.integers(0, 4)):
            side = rng.choice([-1, 1])
            kind = rng.choice(["container", "trailer", "kiosk"], p=[0.45, 0.35, 0.2])
            l, w, h, lift = {"container": (rng.uniform(2.0, 6.1), rng.uniform(1.6, 2.5), rng.uniform(0.9, 2.6), 0.0),
                             "trailer": (rng.uniform(2.0, 4.5), rng.uniform(1.4, 2.1), rng.uniform(0.4, 1.6),
                                         rng.uniform(0.35, 0.6)),
                             "kiosk": (rng.uniform(1.0, 2.5), rng.uniform(1.0, 2.5), rng.uniform(2.0, 2.8), 0.0)}[kind]
            if rng.random() < 0.4:
                across, yaw = side * (street.half_width - w / 2 - rng.uniform(0.1, 0.5)), rng.normal(0, 0.05)
            else:
                across = side * rng.uniform(street.half_width + 1.5, street.half_width + 14)
                yaw = rng.uniform(-math.pi, math.pi)
            self.clutter(rng.uniform(4, 60), across, l, w, h, yaw, rng.uniform(0.1, 0.6), lift=lift)


def _scene(rng: np.random.Generator) -> tuple[_Street, list[SceneObject], list[np.ndarray], list[int]]:
    """The street, its labelled objects, its unlabelled primitives, and which of those (indices) are the hard
    negatives placed clear of every labelled object. The labelled objects come first (placed clutter keeps clear
    of them), then each side's roadside, then the car-sized boxes that are not cars."""
    scene = _SceneBuilder(rng)
    scene.parked_rows()
    scene.traffic()
    for side in (-1, 1):
        back = scene.sidewalk_and_verge(side)
        scene.facades(side, back)
        scene.sidewalk_edge(side, back)
        scene.poles_and_vegetation(side)
        scene.street_furniture(side)
    scene.car_sized_negatives()
    return scene.street, scene.objects, scene.static, scene.negatives


def _ray_directions(elevations: np.ndarray = ELEVATIONS) -> np.ndarray:
    """``[64, A, 3]`` unit ray directions (beam, azimuth)."""
    el, az = np.meshgrid(elevations, AZIMUTHS, indexing="ij")
    return np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=-1)


_DIRECTIONS = _ray_directions()


def _cast_box(part: np.ndarray) -> tuple[slice, np.ndarray, np.ndarray, np.ndarray]:
    """Hit distances of the rays through one oriented box, restricted to the azimuth columns it spans.

    Returns the column slice and, for those columns (each ``[64, columns]``), the entry distance (inf where
    missed), whether the ray hits, and the chord length inside the box (0 where missed)."""
    x, y, z, l, w, h, yaw = part[:7]
    c, s = math.cos(yaw), math.sin(yaw)
    corners = np.array([[x + dx * c - dy * s, y + dx * s + dy * c] for dx in (-l / 2, l / 2) for dy in (-w / 2, w / 2)])
    angles = np.arctan2(corners[:, 1], corners[:, 0])
    if np.hypot(x, y) < np.hypot(l, w) / 2 or angles.max() - angles.min() > math.pi:
        return slice(0, 0), np.zeros((64, 0)), np.zeros((64, 0), bool), np.zeros((64, 0))
    lo = int(np.searchsorted(AZIMUTHS, angles.min()))
    hi = int(np.searchsorted(AZIMUTHS, angles.max()))
    columns = slice(max(lo - 1, 0), min(hi + 1, len(AZIMUTHS)))
    d = _DIRECTIONS[:, columns]
    # Ray origin is the sensor (0, 0, 0); express the rays in the box frame.
    ox, oy, oz = -x * c - y * s, x * s - y * c, -z
    dx = d[..., 0] * c + d[..., 1] * s
    dy = -d[..., 0] * s + d[..., 1] * c
    dz = d[..., 2]
    t_near = np.full(d.shape[:2], -np.inf)
    t_far = np.full(d.shape[:2], np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        for origin, direction, half in ((ox, dx, l / 2), (oy, dy, w / 2), (oz, dz, h / 2)):
            t1 = (-half - origin) / direction
            t2 = (half - origin) / direction
            inside = np.abs(origin) <= half
            parallel = direction == 0
            t1 = np.where(parallel, np.where(inside, -np.inf, np.inf), t1)
            t2 = np.where(parallel, np.where(inside, np.inf, -np.inf), t2)
            t_near = np.maximum(t_near, np.minimum(t1, t2))
            t_far = np.minimum(t_far, np.maximum(t1, t2))
    hit = (t_near <= t_far) & (t_near > 0)
    return columns, np.where(hit, t_near, np.inf), hit, np.where(hit, t_far - t_near, 0.0)


def _porous(t: np.ndarray, hit: np.ndarray, chord: np.ndarray, porosity: float,
            rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Foliage and fences: a share ``0.6 * porosity`` of the rays that hit pass through untouched (they go on to
    whatever lies behind); the others return from a depth drawn uniformly over the first ``porosity`` of their
    chord. Returns the new hit distances (inf where passed) and hit mask."""
    hit = hit & (rng.random(hit.shape) >= 0.6 * porosity)
    return np.where(hit, t + porosity * rng.random(hit.shape) * chord, np.inf), hit


def generate_frame(seed: int) -> tuple[np.ndarray, list[KittiObject]]:
    """One scene: points ``[N, 4]`` float32 (x, y, z, reflectance) and its KITTI labels (camera frame)."""
    rng = np.random.default_rng(seed)
    street, objects, static, _ = _scene(rng)
    shape = _DIRECTIONS.shape[:2]
    # Ground: z = -h + a x + b y  =>  t = -h / (dz - a dx - b dy)
    denominator = _DIRECTIONS[..., 2] - street.slope[0] * _DIRECTIONS[..., 0] - street.slope[1] * _DIRECTIONS[..., 1]
    with np.errstate(divide="ignore"):
        depth = np.where(denominator < 0, -SENSOR_HEIGHT / denominator, np.inf)
    reflect = np.full(shape, 0.0)
    reflect[:] = rng.uniform(0.15, 0.45)  # asphalt: real frames put 0.38 of their points in 0.3-0.5
    glass = np.zeros(shape)
    owner = np.full(shape, -1)
    would_hit = np.zeros(len(objects))
    primitives = [(part, -1) for part in static] + [(part, i) for i, o in enumerate(objects) for part in o.parts]
    object_hits = [np.zeros(shape, bool) for _ in objects]
    for part, index in primitives:
        columns, t, hit, chord = _cast_box(part)
        if t.size == 0:
            continue
        if part[9] > 0:
            t, hit = _porous(t, hit, chord, part[9], rng)
        if index >= 0:
            object_hits[index][:, columns] |= hit
        closer = t < depth[:, columns]
        depth[:, columns] = np.where(closer, t, depth[:, columns])
        reflect[:, columns] = np.where(closer, part[7], reflect[:, columns])
        glass[:, columns] = np.where(closer, part[8], glass[:, columns])
        owner[:, columns] = np.where(closer, index, owner[:, columns])
    for i, hits in enumerate(object_hits):
        would_hit[i] = hits.sum()

    measured = depth + rng.normal(0, 0.02, shape)
    keep = np.isfinite(depth) & (depth < MAX_RANGE)
    dropout = 0.04 + 0.25 * np.clip(depth / MAX_RANGE, 0, 1) + 0.6 * glass
    keep &= rng.random(shape) >= dropout
    # Cast along the nominal directions, placed along ones off by each laser's calibration error: the same as
    # casting along the true ones and placing along the nominal. Its own generator, so that a frame's scene,
    # noise and labels draw what they drew before the error existed (version 5's frame, its points turned; the
    # labels count the turned points).
    errors = np.random.default_rng((seed, 6)).normal(0.0, BEAM_ELEVATION_ERROR, len(ELEVATIONS))
    xyz = _ray_directions(ELEVATIONS + errors) * np.where(keep, measured, 0)[..., None]
    intensity = np.clip(reflect * (1 - 0.3 * np.clip(depth / 80, 0, 1)) + rng.normal(0, 0.04, shape), 0, 0.99)
    points = np.concatenate([xyz[keep], intensity[keep][:, None]], axis=1).astype(np.float32)
    # Visibility is the share of the object's rays that reached it first, before the sensor's dropout (windows
    # drop most of theirs, and that is not occlusion); the label count is what a reader finds inside its box.
    reached = np.isfinite(depth) & (depth < MAX_RANGE)
    first_hits = np.array([np.sum(reached & (owner == i)) for i in range(len(objects))])
    return points, _labels(objects, points, first_hits, would_hit)


def _points_in_box(points: np.ndarray, box: np.ndarray) -> int:
    d = points[:, :3].astype(np.float64) - box[:3]
    c, s = math.cos(-box[6]), math.sin(-box[6])
    u, v = d[:, 0] * c - d[:, 1] * s, d[:, 0] * s + d[:, 1] * c
    return int(((np.abs(u) <= box[3] / 2) & (np.abs(v) <= box[4] / 2) & (np.abs(d[:, 2]) <= box[5] / 2)).sum())


def _labels(objects: list[SceneObject], points: np.ndarray, first_hits: np.ndarray,
            would_hit: np.ndarray) -> list[KittiObject]:
    calib = KITTI_CALIBRATION
    labels = []
    if not objects:
        return labels
    boxes = np.stack([o.box for o in objects])
    boxes_2d, truncation = boxes_2d_from_lidar(boxes, calib)
    camera = lidar_to_camera_boxes(boxes, calib)
    for i, obj in enumerate(objects):
        if truncation[i] >= 0.99 or boxes_2d[i, 2] - boxes_2d[i, 0] < 1:
            continue  # outside the camera's view: KITTI labels only what image 2 sees
        # The box as a reader gets it back from the label file (centimetre rounding included).
        written = np.round(camera[i], 2)
        count = _points_in_box(points, camera_to_lidar_boxes(written[None], calib)[0])
        if count == 0:
            continue
        if count < 5 and obj.kind in ("Car", "Van"):
            labels.append(KittiObject("DontCare", -1, -1, -10, boxes_2d[i], np.array([-1.0, -1, -1]),
                                      np.array([-1000.0, -1000, -1000]), -10))
            continue
        visible = first_hits[i] / max(would_hit[i], 1)
        occluded = 0 if visible >= 0.8 else 1 if visible >= 0.5 else 2 if visible >= 0.2 else 3
        x, y, z, l, h, w, ry = camera[i]
        alpha = (ry - math.atan2(x, z) + math.pi) % (2 * math.pi) - math.pi
        labels.append(KittiObject(obj.kind, float(round(truncation[i], 2)), occluded, alpha, boxes_2d[i],
                                  np.array([h, w, l]), np.array([x, y, z]), float(ry)))
    return labels


def dataset_marker(frames: int, seed: int) -> str:
    """The ``SYNTH.txt`` line that names what wrote a folder: this generator's version, the seed, the frames."""
    return f"tadp synth generator version {SYNTH_VERSION}, seed {seed}, frames {frames}\n"


def is_current(out: str | Path, frames: int, seed: int) -> bool:
    """Whether ``out`` holds ``frames`` scenes from ``seed`` written by this generator version."""
    marker = Path(out) / "SYNTH.txt"
    return marker.is_file() and marker.read_text() == dataset_marker(frames, seed)


def write_dataset(out: str | Path, frames: int, seed: int, progress: bool = True) -> Path:
    """Write ``frames`` scenes (seeds ``seed``, ``seed + 1``, ...) as KITTI velodyne/, label_2/, calib/.

    A folder this generator wrote before (its ``SYNTH.txt``) loses its old frames first, so none of another
    version's or seed's stay behind; the marker is written last, so an interrupted run leaves none."""
    out = Path(out)
    marker = out / "SYNTH.txt"
    if marker.is_file():
        marker.unlink()
        for sub, suffix in (("velodyne", ".bin"), ("label_2", ".txt"), ("calib", ".txt")):
            for old in (out / sub).glob(f"{'[0-9]' * 6}{suffix}"):
                old.unlink()
    for sub in ("velodyne", "label_2", "calib"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    indices = range(frames)
    if progress:
        from tqdm import tqdm

        indices = tqdm(indices, desc="synth", unit="frame")
    calib_text = KITTI_CALIBRATION.to_text()
    for i in indices:
        points, labels = generate_frame(seed + i)
        name = f"{i:06d}"
        points.tofile(out / "velodyne" / f"{name}.bin")
        write_labels(out / "label_2" / f"{name}.txt", labels)
        (out / "calib" / f"{name}.txt").write_text(calib_text)
    marker.write_text(dataset_marker(frames, seed))
    return out
