"""Object models of the synthetic world: vehicles, people, two-wheelers, trees, poles, signs.

A model is a tuple of primitives in its own frame (x forward, y left, z up from its support);
``SceneBuilder`` places models into the sensor frame and freezes them into a ``Scene``.

Where the numbers come from: the inline numbers are dimensions in metres of ordinary objects
(passenger cars 3.6-5.3 m long and 1.6-2.0 m wide, trucks, vans, persons 1.5-1.95 m tall, bicycles,
street trees, lamp posts, signs), each drawn uniformly from a range set by hand around common
values, and reflectivities in KITTI's reflectance units (0-1). The ones compared with the real
scans are named (``STREET_TREE_CLEARANCE``, ``RETRO_SIGN_SHARE``, ...) or say so where they stand.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from scan.synth.scene import (
    BICYCLE, BICYCLIST, BOX, CAR, CYLINDER, ELLIPSOID, GroundLayout, MOTORCYCLE, MOTORCYCLIST,
    OTHER_VEHICLE, PERSON, POLE, Scene, TRAFFIC_SIGN, TRUCK, TRUNK, UNLABELED, VEGETATION, uniform,
)

@dataclass(frozen=True)
class Part:
    """One primitive of a model, in the model's frame (x forward, y left, z up from its support)."""

    kind: int
    center: tuple[float, float, float]
    size: tuple[float, float, float]
    semantic: int
    reflectivity: float
    texture: float = 0.03
    porosity: float = 0.0
    yaw: float = 0.0


@dataclass(frozen=True)
class Model:
    """A thing or a piece of stuff: parts plus the half length/width of its footprint (metres)."""

    parts: tuple[Part, ...]
    half_length: float
    half_width: float
    thing: bool


def box_part(x, y, z0, z1, hl, hw, sem, refl, texture=0.03, porosity=0.0, yaw=0.0) -> Part:
    return Part(BOX, (x, y, (z0 + z1) / 2), (hl, hw, (z1 - z0) / 2), sem, refl, texture, porosity, yaw)


def cylinder_part(x, y, z0, z1, r, sem, refl, texture=0.03, porosity=0.0) -> Part:
    return Part(CYLINDER, (x, y, (z0 + z1) / 2), (r, r, (z1 - z0) / 2), sem, refl, texture, porosity)


def ellipsoid_part(x, y, z, rx, ry, rz, sem, refl, texture=0.03, porosity=0.0, yaw=0.0) -> Part:
    return Part(ELLIPSOID, (x, y, z), (rx, ry, rz), sem, refl, texture, porosity, yaw)


class SceneBuilder:
    """Collects primitives in the sensor frame; ``freeze`` turns them into a ``Scene``."""

    def __init__(self) -> None:
        self.rows: list[tuple] = []
        self.next_instance = 1

    def add(self, kind, center, size, yaw, porosity, semantic, instance, reflectivity, texture) -> int:
        self.rows.append((kind, center, size, yaw, porosity, semantic, instance, reflectivity, texture))
        return len(self.rows) - 1

    def add_model(self, model: Model, x: float, y: float, z: float, yaw: float) -> int:
        """Place ``model`` with its origin at (x, y, z), turned by yaw; returns its instance (0: stuff)."""
        inst = 0
        if model.thing:
            inst = self.next_instance
            self.next_instance += 1
        c, s = math.cos(yaw), math.sin(yaw)
        for pt in model.parts:
            lx, ly, lz = pt.center
            self.add(pt.kind, (x + c * lx - s * ly, y + s * lx + c * ly, z + lz), pt.size, yaw + pt.yaw,
                     pt.porosity, pt.semantic, inst if pt.semantic > 1 else 0, pt.reflectivity, pt.texture)
        return inst

    def freeze(self, salt: int, layout: GroundLayout | None) -> Scene:
        r = self.rows
        return Scene(
            kind=np.array([x[0] for x in r], dtype=np.int8),
            center=np.array([x[1] for x in r], dtype=np.float64).reshape(-1, 3),
            size=np.array([x[2] for x in r], dtype=np.float64).reshape(-1, 3),
            yaw=np.array([x[3] for x in r], dtype=np.float64),
            porosity=np.array([x[4] for x in r], dtype=np.float64),
            semantic=np.array([x[5] for x in r], dtype=np.int64),
            instance=np.array([x[6] for x in r], dtype=np.int64),
            reflectivity=np.array([x[7] for x in r], dtype=np.float64),
            texture=np.array([x[8] for x in r], dtype=np.float64),
            salt=salt,
            layout=layout,
        )


class Occupancy:
    """Ground footprints already taken, on a 0.2 m grid in the street frame (s, v in +-ext m)."""

    CELL = 0.2
    EXT = 100.0

    def __init__(self, ext: float = EXT) -> None:
        self.EXT = float(ext)
        n = int(2 * self.EXT / self.CELL)
        self.grid = np.zeros((n, n), dtype=bool)

    def _cells(self, s, v, yaw, hl, hw):
        r = math.hypot(hl, hw)
        n = self.grid.shape[0]
        i0 = max(int((s - r + self.EXT) / self.CELL), 0)
        i1 = min(int((s + r + self.EXT) / self.CELL) + 1, n)
        j0 = max(int((v - r + self.EXT) / self.CELL), 0)
        j1 = min(int((v + r + self.EXT) / self.CELL) + 1, n)
        if i0 >= i1 or j0 >= j1:
            return None
        cs = (np.arange(i0, i1) + 0.5) * self.CELL - self.EXT - s
        cv = (np.arange(j0, j1) + 0.5) * self.CELL - self.EXT - v
        c, sn = math.cos(yaw), math.sin(yaw)
        a = np.abs(c * cs[:, None] + sn * cv[None, :]) <= hl
        b = np.abs(-sn * cs[:, None] + c * cv[None, :]) <= hw
        return (slice(i0, i1), slice(j0, j1)), a & b

    def free(self, s, v, yaw, hl, hw, margin=0.1) -> bool:
        """Whether the footprint (grown by margin) is free; off the grid counts as free."""
        got = self._cells(s, v, yaw, hl + margin, hw + margin)
        return got is None or not np.any(self.grid[got[0]] & got[1])

    def place(self, s, v, yaw, hl, hw, margin=0.1, force=False) -> bool:
        """Take the footprint if it is free (or ``force``); returns whether it was taken."""
        got = self._cells(s, v, yaw, hl + margin, hw + margin)
        if got is None:
            return False
        sl, m = got
        if not force and np.any(self.grid[sl] & m):
            return False
        got = self._cells(s, v, yaw, hl, hw)
        if got is not None:
            self.grid[got[0]] |= got[1]
        return True


# ------------------------------------------------------------------------------------- models



def car_model(rng) -> Model:
    big = rng.random() < 0.25
    L = uniform(rng, 4.5, 5.3) if big else uniform(rng, 3.6, 4.9)
    W = uniform(rng, 1.75, 2.0) if big else uniform(rng, 1.62, 1.9)
    H = uniform(rng, 1.62, 1.98) if big else uniform(rng, 1.36, 1.58)
    clr = uniform(rng, 0.16, 0.3)
    belt = clr + uniform(rng, 0.5, 0.62) + (0.12 if big else 0.0)
    # Dark and glossy paint is common and returns little or nothing (45 % of real car points are 0).
    paint = uniform(rng, 0.01, 0.06) if rng.random() < 0.35 else 0.08 + 0.6 * float(rng.beta(1.3, 3.0))
    lc = L * (uniform(rng, 0.6, 0.78) if big else uniform(rng, 0.45, 0.6))
    xc = -L * uniform(rng, 0.0, 0.1) if not big else -(L - lc) / 2 + uniform(rng, 0.1, 0.5)
    rw = uniform(rng, 0.29, 0.35)
    parts = [
        box_part(0, 0, clr, belt, L / 2, W / 2, CAR, paint),
        box_part(xc, 0, belt, H, lc / 2, W / 2 - uniform(rng, 0.05, 0.12), CAR, uniform(rng, 0.0, 0.05), porosity=0.2),
    ]
    for sx in (1, -1):
        for sy in (1, -1):
            parts.append(box_part(sx * (L / 2 - 0.8), sy * (W / 2 - 0.14), 0.0, 2 * rw, rw, 0.12, CAR, 0.06))
        parts.append(box_part(sx * (L / 2 + 0.01), 0, clr + 0.18, clr + 0.3, 0.012, 0.26, CAR, 0.85))
    return Model(tuple(parts), L / 2 + 0.02, W / 2, True)


def truck_model(rng) -> Model:
    W = uniform(rng, 2.35, 2.55)
    semi = rng.random() < 0.5
    lcab, hcab = uniform(rng, 1.9, 2.4), uniform(rng, 2.7, 3.3)
    lbox = uniform(rng, 10.0, 13.6) if semi else uniform(rng, 4.0, 7.5)
    hbox, floor = uniform(rng, 3.3, 4.0), uniform(rng, 1.0, 1.3)
    gap = uniform(rng, 0.25, 0.6)
    lt = lcab + gap + lbox
    xf = lt / 2
    cab_refl = uniform(rng, 0.1, 0.6)
    box_refl = uniform(rng, 0.2, 0.65)
    xb = -lt / 2 + lbox / 2
    parts = [box_part(xf - lcab / 2, 0, 0.5, hcab, lcab / 2, W / 2, TRUCK, cab_refl),
             box_part(xf - lcab / 2 + 0.1, 0, hcab - 0.01, hcab + 0.4, lcab / 2 - 0.3, W / 2 - 0.2, TRUCK,
                 cab_refl) if rng.random() < 0.4 else None,
             box_part(0, 0, 0.55, floor, lt / 2 - 0.2, W / 2 - 0.35, TRUCK, 0.1)]
    if rng.random() < 0.15:  # tanker
        parts.append(ellipsoid_part(xb, 0, floor + (hbox - floor) / 2, lbox / 2, W / 2, (hbox - floor) / 2,
                         TRUCK, box_refl))
    else:
        parts.append(box_part(xb, 0, floor, hbox, lbox / 2, W / 2, TRUCK, box_refl))
    axles = [xf - lcab * 0.55, -lt / 2 + 1.0, -lt / 2 + 2.4]
    if semi:
        axles += [-lt / 2 + 3.8, xf - lcab - gap - 1.0]
    for ax in axles:
        for sy in (1, -1):
            parts.append(box_part(ax, sy * (W / 2 - 0.25), 0.0, 1.0, 0.5, 0.22, TRUCK, 0.06))
    return Model(tuple(p for p in parts if p is not None), lt / 2, W / 2, True)


def other_vehicle_model(rng) -> Model:
    kind = rng.choice(3, p=[0.45, 0.25, 0.3])
    parts: list[Part] = []
    if kind == 0:  # bus
        L = uniform(rng, 10.5, 13.5) if rng.random() < 0.85 else uniform(rng, 17.0, 18.5)
        W, H, clr = uniform(rng, 2.45, 2.55), uniform(rng, 2.9, 3.35), uniform(rng, 0.28, 0.35)
        refl = uniform(rng, 0.25, 0.6)
        parts += [box_part(0, 0, clr, H, L / 2, W / 2, OTHER_VEHICLE, refl),
                  box_part(0, 0, clr + 0.9, H - 0.35, L / 2 - 0.3, W / 2 + 0.01, OTHER_VEHICLE, 0.07, porosity=0.25),
                  box_part(uniform(rng, -2, 2), 0, H, H + 0.3, uniform(rng, 1.0, 2.0), 0.8, OTHER_VEHICLE, refl)]
        axles = [L / 2 - 2.6, -L / 2 + 3.0] + ([0.0] if L > 15 else [])
        hl, hw, wr = L / 2, W / 2, 0.5
    elif kind == 1:  # caravan
        L, W, H = uniform(rng, 5.0, 7.5), uniform(rng, 2.1, 2.4), uniform(rng, 2.5, 2.9)
        refl = uniform(rng, 0.45, 0.75)
        parts += [box_part(0, 0, 0.35, H, L / 2, W / 2, OTHER_VEHICLE, refl),
                  box_part(L / 2 + 0.6, 0, 0.35, 0.5, 0.6, 0.08, OTHER_VEHICLE, 0.15)]
        axles = [-0.2]
        hl, hw, wr = L / 2 + 1.2, W / 2, 0.33
    else:  # trailer
        L, W = uniform(rng, 2.0, 4.0), uniform(rng, 1.4, 2.1)
        top = 0.55 + uniform(rng, 0.35, 1.6)
        refl = uniform(rng, 0.15, 0.5)
        parts += [box_part(0, 0, 0.55, top, L / 2, W / 2, OTHER_VEHICLE, refl),
                  box_part(L / 2 + 0.6, 0, 0.4, 0.52, 0.6, 0.06, OTHER_VEHICLE, 0.15)]
        axles = [0.0]
        hl, hw, wr = L / 2 + 1.2, W / 2 + 0.1, 0.3
    for ax in axles:
        for sy in (1, -1):
            parts.append(box_part(ax, sy * (hw - 0.2), 0.0, 2 * wr, wr, 0.15, OTHER_VEHICLE, 0.06))
    return Model(tuple(parts), hl, hw, True)


def _person_parts(rng, sem: int, x0=0.0, z0=0.0, height=None, stride=None) -> list[Part]:
    H = height if height is not None else uniform(rng, 1.5, 1.95)
    refl = uniform(rng, 0.08, 0.55)
    skin = uniform(rng, 0.25, 0.5)
    hip, shoulder = 0.48 * H, 0.82 * H
    tw = uniform(rng, 0.16, 0.23)
    st = uniform(rng, -0.15, 0.15) if stride is None else stride
    lr = uniform(rng, 0.06, 0.085)
    return [
        cylinder_part(x0 + st, 0.1, z0, z0 + hip, lr, sem, refl),
        cylinder_part(x0 - st, -0.1, z0, z0 + hip, lr, sem, refl),
        ellipsoid_part(x0, 0, z0 + (hip + shoulder) / 2, uniform(rng, 0.11, 0.16), tw, (shoulder - hip) / 2 + 0.05, sem,
                       refl),
        ellipsoid_part(x0, 0, z0 + H - 0.11, 0.1, 0.085, 0.115, sem, skin),
        cylinder_part(x0, tw + 0.05, z0 + 0.5 * H, z0 + 0.8 * H, 0.045, sem, refl),
        cylinder_part(x0, -tw - 0.05, z0 + 0.5 * H, z0 + 0.8 * H, 0.045, sem, refl),
    ]


def person_model(rng) -> Model:
    return Model(tuple(_person_parts(rng, PERSON)), 0.22, 0.3, True)


def _bicycle_parts(rng, sem: int) -> tuple[list[Part], float]:
    rw, wb = uniform(rng, 0.31, 0.36), uniform(rng, 0.98, 1.1)
    refl = uniform(rng, 0.1, 0.6)
    parts = [
        ellipsoid_part(wb / 2, 0, rw, rw, 0.03, rw, sem, 0.1),
        ellipsoid_part(-wb / 2, 0, rw, rw, 0.03, rw, sem, 0.1),
        box_part(0.05, 0, 0.72, 0.8, 0.32, 0.03, sem, refl),  # top tube
        box_part(-0.22, 0, 0.35, 0.92, 0.03, 0.03, sem, refl),  # seat tube + post
        box_part(-0.22, 0, 0.92, 0.97, 0.13, 0.07, sem, 0.1),  # saddle
        box_part(wb / 2 - 0.12, 0, rw, 1.0, 0.03, 0.03, sem, refl),  # fork + head tube
        box_part(wb / 2 - 0.12, 0, 1.0, 1.04, 0.03, 0.28, sem, refl),  # handlebar
        box_part(-wb / 4, 0, 0.3, 0.38, wb / 4, 0.04, sem, refl),  # chain stay
    ]
    return parts, wb / 2 + rw


def _rider_parts(rng, sem: int, seat_x: float, seat_z: float, hand_x: float, hand_z: float,
                 helmet: bool) -> list[Part]:
    refl = uniform(rng, 0.08, 0.55)
    torso_h = uniform(rng, 0.5, 0.62)
    tx = (seat_x + hand_x) / 2 - 0.05
    return [
        ellipsoid_part(seat_x + 0.1, 0, seat_z - 0.25, 0.22, 0.17, 0.3, sem, refl),  # legs
        ellipsoid_part(tx, 0, seat_z + torso_h / 2 + 0.05, 0.2, uniform(rng, 0.17, 0.22), torso_h / 2 + 0.05, sem,
                       refl),
        ellipsoid_part(tx + 0.12, 0, seat_z + torso_h + 0.2, 0.14 if helmet else 0.1, 0.13 if helmet else 0.085,
            0.14 if helmet else 0.115, sem, uniform(rng, 0.2, 0.8) if helmet else uniform(rng, 0.25, 0.5)),
        box_part((tx + hand_x) / 2, 0.2, hand_z, hand_z + 0.1, abs(hand_x - tx) / 2 + 0.05, 0.05, sem, refl),
        box_part((tx + hand_x) / 2, -0.2, hand_z, hand_z + 0.1, abs(hand_x - tx) / 2 + 0.05, 0.05, sem, refl),
    ]


def bicycle_model(rng) -> Model:
    parts, hl = _bicycle_parts(rng, BICYCLE)
    return Model(tuple(parts), hl, 0.3, True)


def bicyclist_model(rng) -> Model:
    parts, hl = _bicycle_parts(rng, BICYCLIST)
    parts += _rider_parts(rng, BICYCLIST, -0.22, 0.97, 0.4, 1.0, helmet=rng.random() < 0.5)
    return Model(tuple(parts), hl, 0.32, True)


def _motorcycle_parts(rng, sem: int) -> tuple[list[Part], float]:
    rw, wb = uniform(rng, 0.29, 0.34), uniform(rng, 1.35, 1.6)
    refl = uniform(rng, 0.1, 0.7)
    parts = [
        ellipsoid_part(wb / 2, 0, rw, rw, 0.06, rw, sem, 0.08),
        ellipsoid_part(-wb / 2, 0, rw, rw, 0.06, rw, sem, 0.08),
        ellipsoid_part(0.0, 0, 0.6, wb / 2 - 0.05, uniform(rng, 0.18, 0.26), 0.3, sem, refl),  # engine + tank
        box_part(-0.3, 0, 0.75, 0.88, 0.35, 0.14, sem, 0.1),  # seat
        box_part(wb / 2 - 0.2, 0, 0.35, 1.05, 0.04, 0.08, sem, refl),  # fork
        box_part(wb / 2 - 0.25, 0, 1.0, 1.06, 0.04, 0.36, sem, refl),  # handlebar
    ]
    return parts, wb / 2 + rw


def motorcycle_model(rng) -> Model:
    parts, hl = _motorcycle_parts(rng, MOTORCYCLE)
    return Model(tuple(parts), hl, 0.42, True)


def motorcyclist_model(rng) -> Model:
    parts, hl = _motorcycle_parts(rng, MOTORCYCLIST)
    parts += _rider_parts(rng, MOTORCYCLIST, -0.3, 0.88, 0.45, 1.02, helmet=True)
    return Model(tuple(parts), hl, 0.45, True)


THING_MODELS: dict[int, Callable[[np.random.Generator], Model]] = {
    CAR: car_model, BICYCLE: bicycle_model, MOTORCYCLE: motorcycle_model, TRUCK: truck_model,
    OTHER_VEHICLE: other_vehicle_model, PERSON: person_model, BICYCLIST: bicyclist_model,
    MOTORCYCLIST: motorcyclist_model,
}


#: Street trees' clear trunk: the height of the canopy's lower edge above the ground for big
#: deciduous trees, and the trunk radius. On the SemanticKITTI sample the trunks are 0.43-0.45 m
#: wide at 7 m, and beyond 20 m most have no vegetation within 1.5 m below the top beam (2.5-3 m
#: up there): a bare column of trunk size must be a trunk too, not only a person or a pole.
STREET_TREE_CLEARANCE = (1.5, 4.0)
STREET_TREE_RADIUS = (0.12, 0.3)


def tree_model(rng, big: bool = True) -> Model:
    """A tree: a trunk and a canopy of one to three ellipsoids; ``big`` for a street tree."""
    conifer = rng.random() < 0.15
    r = uniform(rng, *STREET_TREE_RADIUS) if big else uniform(rng, 0.06, 0.14)
    veg = uniform(rng, 0.45, 0.75)
    porosity = uniform(rng, 0.12, 0.35)
    trunk_refl = uniform(rng, 0.25, 0.45)
    if conifer:
        rx, rz = uniform(rng, 1.0, 2.2), uniform(rng, 3.0, 6.0)
        ht = uniform(rng, 0.8, 1.5)
        parts = [cylinder_part(0, 0, -0.05, ht + rz, r, TRUNK, trunk_refl, 0.05),
                 ellipsoid_part(0, 0, ht + rz, rx, rx, rz, VEGETATION, veg, 0.1, porosity)]
        return Model(tuple(parts), r, r, False)
    rx = uniform(rng, 1.8, 4.5) if big else uniform(rng, 0.9, 1.8)
    rz = rx * uniform(rng, 0.7, 1.2)
    clear = uniform(rng, *STREET_TREE_CLEARANCE) if big else uniform(rng, 0.7, 1.9)
    cz = clear + rz  # the canopy's centre; its lower edge is at ``clear``
    parts = [cylinder_part(0, 0, -0.05, clear + rz * 0.45, r, TRUNK, trunk_refl, 0.05),
             ellipsoid_part(0, 0, cz, rx, rx * uniform(rng, 0.8, 1.1), rz, VEGETATION, veg, 0.1, porosity,
                 uniform(rng, 0, math.pi))]
    for _ in range(int(rng.integers(0, 3))):
        a = uniform(rng, 0, 2 * math.pi)
        rr = rx * uniform(rng, 0.5, 0.8)
        rzz = rr * uniform(rng, 0.7, 1.0)
        # A side lobe hangs no lower than the canopy: the trunk stays clear up to ``clear``.
        z = max(cz + rz * uniform(rng, -0.25, 0.35), clear + rzz)
        parts.append(ellipsoid_part(math.cos(a) * rx * 0.6, math.sin(a) * rx * 0.6, z,
                         rr, rr, rzz, VEGETATION, veg, 0.1, porosity))
    return Model(tuple(parts), r, r, False)


def bush_model(rng) -> Model:
    big = rng.random() < 0.3
    rx, ry = uniform(rng, 0.4, 1.6) * (1.6 if big else 1.0), uniform(rng, 0.4, 1.4) * (1.4 if big else 1.0)
    rz = uniform(rng, 0.4, 1.1) * (1.3 if big else 1.0)
    return Model((ellipsoid_part(0, 0, rz * 0.65, rx, ry, rz, VEGETATION, uniform(rng, 0.45, 0.75), 0.1,
                       uniform(rng, 0.05, 0.25)),), rx, ry, False)


def lamp_model(rng) -> Model:
    h, r = uniform(rng, 5.0, 9.0), uniform(rng, 0.07, 0.14)
    refl = uniform(rng, 0.18, 0.4)
    arm = uniform(rng, 0.8, 2.5)
    parts = [cylinder_part(0, 0, 0.0, h, r, POLE, refl),
             box_part(arm / 2, 0, h - 0.12, h - 0.04, arm / 2, 0.05, POLE, refl),
             box_part(arm, 0, h - 0.2, h - 0.04, 0.3, 0.15, POLE, refl)]
    if rng.random() < 0.25:  # a sign on the lamp post
        z = uniform(rng, 2.2, 3.0)
        hh, hw = uniform(rng, 0.5, 0.8), uniform(rng, 0.28, 0.42)
        face, back = _sign_faces(rng)
        parts.append(box_part(0.0, 0.14, z, z + hh, hw, 0.01, TRAFFIC_SIGN, face))
        parts.append(box_part(0.0, 0.12, z, z + hh, hw, 0.01, TRAFFIC_SIGN, back))
    return Model(tuple(parts), r + 0.05, r + 0.05, False)


#: Share of signs whose face is retro-reflective. Real sign points are far
#: darker than a field of retro-reflective faces: mean intensity 0.40 on the SemanticKITTI sample
#: and 0.26 on KITTI-360, a fifth of them exactly 0, against 0.66 and 3 % when every face is retro-reflective. Signs
#: are seen from behind and edge-on, and street-name plates, boards and old faces are not
#: retro-reflective.
RETRO_SIGN_SHARE = 0.5


def _sign_faces(rng) -> tuple[float, float]:
    """Reflectivities of a sign's face and of its plain metal back."""
    face = uniform(rng, 0.75, 0.99) if rng.random() < RETRO_SIGN_SHARE else uniform(rng, 0.2, 0.6)
    return face, uniform(rng, 0.05, 0.35)


def sign_model(rng) -> Model:
    h, r = uniform(rng, 1.8, 3.2), uniform(rng, 0.03, 0.05)
    parts = [cylinder_part(0, 0, 0.0, h, r, POLE, uniform(rng, 0.2, 0.4))]
    z = h
    for _ in range(1 if rng.random() < 0.6 else 2):
        refl, back = _sign_faces(rng)  # the face towards +x, the back behind it
        half = uniform(rng, 0.28, 0.45)
        if rng.random() < 0.5:
            parts.append(ellipsoid_part(0.065, 0, z - half, 0.012, half, half, TRAFFIC_SIGN, refl))
            parts.append(ellipsoid_part(0.045, 0, z - half, 0.012, half, half, TRAFFIC_SIGN, back))
        else:
            parts.append(box_part(0.065, 0, z - 2 * half, z, 0.01, half, TRAFFIC_SIGN, refl))
            parts.append(box_part(0.045, 0, z - 2 * half, z, 0.01, half, TRAFFIC_SIGN, back))
        z -= 2 * half + 0.08
    return Model(tuple(parts), 0.1, 0.1, False)


def sign_board_model(rng) -> Model:
    """A direction or information board on two posts: 0.8-2.2 m wide, 0.5-1.3 m tall, its lower
    edge 0.5-2.0 m up (SemanticKITTI labels boards as traffic-sign)."""
    w, hb, z0 = uniform(rng, 0.8, 2.2), uniform(rng, 0.5, 1.3), uniform(rng, 0.5, 2.0)
    face, back = _sign_faces(rng)
    r, post_refl = uniform(rng, 0.03, 0.05), uniform(rng, 0.2, 0.4)
    parts = [cylinder_part(0, sy * (w / 2 - 0.1), 0.0, z0 + hb, r, POLE, post_refl) for sy in (1, -1)]
    parts.append(box_part(0.065, 0, z0, z0 + hb, 0.01, w / 2, TRAFFIC_SIGN, face))
    parts.append(box_part(0.045, 0, z0, z0 + hb, 0.01, w / 2, TRAFFIC_SIGN, back))
    return Model(tuple(parts), 0.1, w / 2, False)


def clutter_model(rng) -> Model:
    k = rng.integers(0, 3)
    if k == 0:  # litter bin
        return Model((cylinder_part(0, 0, 0.0, uniform(rng, 0.8, 1.1), uniform(rng, 0.22, 0.35), UNLABELED,
                           uniform(rng, 0.1, 0.5)),), 0.35, 0.35, False)
    if k == 1:  # bench
        refl = uniform(rng, 0.2, 0.5)
        return Model((box_part(0, 0, 0.4, 0.48, 0.9, 0.22, UNLABELED, refl),
                       box_part(0, -0.2, 0.48, 0.9, 0.9, 0.03, UNLABELED, refl)), 0.9, 0.25, False)
    return Model((box_part(0, 0, 0.0, uniform(rng, 1.0, 1.5), uniform(rng, 0.3, 0.6), uniform(rng, 0.25, 0.4),
                           UNLABELED,
                       uniform(rng, 0.2, 0.6)),), 0.6, 0.4, False)


# ----------------------------------------------------------------------------------- the world

