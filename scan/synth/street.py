"""The street world: road, lanes, parking, sidewalks, frontage, furniture, parked and moving things."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from scan.synth.objects import (THING_MODELS, _bx, _Builder, _bush, _car, _clutter, _el, _lamp, _Model, _motorcycle,
                                _motorcyclist, _Occupancy, _other_vehicle, _person, _sign, _sign_board, _tree, _truck,
                                _bicycle, _bicyclist)
from scan.synth.scene import (
    BICYCLE, BOX, BUILDING, CAR, FENCE, GROUND_Z, GroundLayout, MOTORCYCLE, MOTORCYCLIST,
    OTHER_GROUND, OTHER_VEHICLE, PARKING, PLANE, ROAD, SEM_ABSORB, SEM_GROUND, SIDEWALK, TERRAIN,
    BICYCLIST, PERSON, TRUCK, VEGETATION, _u,
)

#: The share of scans that hold each rare thing class (a car is in every scan). Real scans hold most
#: of these classes only now and then: SemanticKITTI publishes point shares of 0.2 % for trucks and
#: other vehicles and 0.01-0.04 % for the two-wheelers and the persons (the ``content`` of
#: ``semantic-kitti.yaml``), against 4.3 % for cars. A generator that puts every class into every
#: scan teaches the model that a real scan must hold them too, and it invents them. These rates keep
#: each class in enough training scans to be learnt; with the densities below they give point shares
#: of half to ten times the published ones (40 held-out scans), a compromise between the prior and
#: the number of examples.
RARE_THING_RATES: dict[int, float] = {
    TRUCK: 0.35, OTHER_VEHICLE: 0.35, PERSON: 0.4, BICYCLE: 0.25, MOTORCYCLE: 0.25,
    BICYCLIST: 0.25, MOTORCYCLIST: 0.15,
}

#: Ranges of the per-street mean reflectivity of asphalt and of sidewalks. They overlap, so that
#: the curb and the layout, not the intensity, are the cue that always holds (a model trained on
#: ranges that only met called any bright flat ground a sidewalk). With the ground's linear
#: spread (``scan.synth.sensor``) they give per-scan medians at 3-15 m of road 0.235 and sidewalk
#: 0.31, against 0.23 / 0.27 and 0.32 / 0.31 on the real sets (SemanticKITTI sample / KITTI-360).
ROAD_REFLECTIVITY: tuple[float, float] = (0.18, 0.36)
SIDEWALK_REFLECTIVITY: tuple[float, float] = (0.25, 0.44)
#: The same for terrain (natural ground, lawns, verges, mounds, medians): median 0.34, real 0.36 / 0.35.
TERRAIN_REFLECTIVITY: tuple[float, float] = (0.32, 0.46)
#: Share of streets with a centre line; edge lines are in half as many, drawn on their own.
MARKED_STREET_SHARE = 0.4
#: Share of streets with a cross street, and the share of those where the sensor is at the
#: junction (cross street's centre 0-8 m ahead or behind). A recording car stops and turns at
#: junctions, and both real sets show it: the SemanticKITTI sample and KITTI-360 scans are taken
#: in or beside one, where the open asphalt reaches far to the side of the car. With every cross
#: street 10-40 m away, a model calls the near, open cross road a sidewalk.
JUNCTION_SHARE, JUNCTION_AT_CAR_SHARE = 0.4, 0.5
#: Share of street sides with a parking lane (parked cars, marked road or parking).
PARKING_SIDE_SHARE = 0.4
#: Share of parking lanes (on either side, where there is one) marked parking rather than road,
#: and the chance that a street without one gets one. SemanticKITTI publishes 1.5 % of points as
#: parking; at 4-5 % a model calls real road beside the curb parking.
PARKING_LANE_SHARE = 0.2
#: Share of street sides with buildings or gardens that have a hedge or shrubs along the back of
#: the sidewalk, as most streets of the KITTI-360 scans do. SemanticKITTI publishes 26.7 % of
#: points as vegetation; without hedges the synthetic share is 12 %.
FRONT_BUSHES_SHARE = 0.5
#: Range (m) of sidewalk widths. The real sets' are 2-2.5 m (SemanticKITTI sample) and 1.5-4 m
#: (KITTI-360), from the lateral class profiles of their ground; at 2.2-5.5 m a lawn 2-3 m from
#: the curb is always sidewalk to a model.
SIDEWALK_WIDTH: tuple[float, float] = (1.5, 4.5)

@dataclass
class _Side:
    sgn: int  # -1 right of the road, +1 left
    edge: float  # v of the road edge
    parking: tuple[float, float] | None  # v band of the parking lane (ordered low, high)
    parking_sem: int
    sidewalk: tuple[float, float]
    grass: tuple[float, float] | None
    curb: float
    front: float  # v where the frontage starts
    kind: str  # buildings, gardens, open

    def out(self, v: float, d: float) -> float:
        """v moved d metres away from the road on this side."""
        return v + self.sgn * d

    @property
    def curb_v(self) -> float:
        """v of the curb (inner edge of the raised band)."""
        return self.parking[1 if self.sgn > 0 else 0] if self.parking else self.edge


def _band(a: float, b: float) -> tuple[float, float]:
    return (min(a, b), max(a, b))


@dataclass
class _World:
    """The street being built (all placement is in the street frame: s along, v across)."""

    rng: np.random.Generator
    heading: float
    b: _Builder = field(default_factory=_Builder)
    occ: _Occupancy = field(default_factory=_Occupancy)
    rects: list[tuple] = field(default_factory=list)
    raised: list[tuple[float, float, float, float, float]] = field(default_factory=list)
    lanes: list[tuple[float, int]] = field(default_factory=list)
    road: tuple[float, float] = (0.0, 0.0)
    sides: list[_Side] = field(default_factory=list)
    intervals: list[tuple[float, float]] = field(default_factory=list)
    cross: tuple[float, float, float] | None = None  # (s centre, road half width, sidewalk width)
    salt: int = 0
    road_refl: float = 0.2
    terrain_refl: float = 0.45
    absent: frozenset[int] = frozenset()  # the rare thing classes this street holds none of
    sidewalk_refl: float = 0.3
    origin: tuple[float, float] = (0.0, 0.0)  # scene-frame x, y (m) of s = v = 0
    # The street a cross-street arm leaves from: the arm paints its ground into the base's layout,
    # stands on the base's slabs and keeps off the base's footprints.
    base: _World | None = None

    S = 85.0

    def world(self, s: float, v: float) -> tuple[float, float]:
        c, sn = math.cos(self.heading), math.sin(self.heading)
        return self.origin[0] + c * s - sn * v, self.origin[1] + sn * s + c * v

    def local(self, xy: np.ndarray) -> np.ndarray:
        """float64[..., 2] street-frame (s, v) of scene-frame points xy (float64[..., 2], m)."""
        c, sn = math.cos(self.heading), math.sin(self.heading)
        x, y = xy[..., 0] - self.origin[0], xy[..., 1] - self.origin[1]
        return np.stack([c * x + sn * y, -sn * x + c * y], axis=-1)

    def _in_base(self, s: float, v: float) -> tuple[float, float]:
        """The base street's (s, v) of this street's (s, v)."""
        assert self.base is not None
        sb, vb = self.base.local(np.array(self.world(s, v)))
        return float(sb), float(vb)

    def support(self, s: float, v: float) -> float:
        """Height (sensor frame z) of the surface something standing at (s, v) stands on."""
        z = GROUND_Z
        for s0, s1, v0, v1, top in self.raised:
            if s0 <= s <= s1 and v0 <= v <= v1:
                z = max(z, top)
        if self.base is not None:
            z = max(z, self.base.support(*self._in_base(s, v)))
        return z

    def rect(self, s0, s1, v0, v1, sem, refl, only_over=-1, period=0.0, duty=0.0) -> None:
        """A ground rectangle of the layout (an arm's goes into its base's, turned into its frame)."""
        if self.base is None:
            self.rects.append((s0, s1, min(v0, v1), max(v0, v1), sem, refl, only_over, period, duty, False))
            return
        (a0, b0), (a1, b1) = self._in_base(s0, v0), self._in_base(s1, v1)
        across = abs(math.cos(self.heading - self.base.heading)) < 0.5  # dashes run along the base's v
        self.base.rects.append((min(a0, a1), max(a0, a1), min(b0, b1), max(b0, b1), sem, refl, only_over, period,
                                duty, across))

    def raised_box(self, s0, s1, v0, v1, top, sem, refl, tex=0.03) -> None:
        """A slab from below the ground to ``top`` metres above it (sidewalks, islands, lawns)."""
        v0, v1 = min(v0, v1), max(v0, v1)
        for a, b in _pieces(s0, s1, 12.0):
            x, y = self.world((a + b) / 2, (v0 + v1) / 2)
            self.b.add(BOX, (x, y, GROUND_Z + (top - 0.3) / 2), ((b - a) / 2, (v1 - v0) / 2, (top + 0.3) / 2),
                       self.heading, 0.0, sem, 0, refl, tex)
        self.raised.append((s0, s1, v0, v1, GROUND_Z + top))

    def place(self, model: _Model, s: float, v: float, yaw: float, margin=0.1, force=False,
              z: float | None = None) -> int | None:
        """Put ``model`` at (s, v) turned by yaw relative to the street; None if the spot is taken
        or the model is of a class this street does not hold."""
        if abs(s) > self.S or abs(v) > self.S:
            return None
        if model.thing and self.absent and any(p.semantic in self.absent for p in model.parts):
            return None
        if self.base is not None and not self.base.occ.free(
                *self._in_base(s, v), yaw + self.heading - self.base.heading, model.half_length, model.half_width,
                margin):
            return None
        if not self.occ.place(s, v, yaw, model.half_length, model.half_width, margin, force):
            return None
        x, y = self.world(s, v)
        zz = self.support(s, v) if z is None else z
        return self.b.add_model(model, x, y, zz, self.heading + yaw)

    def layout(self) -> GroundLayout:
        r = self.rects
        col = lambda i, dt: np.array([x[i] for x in r], dtype=dt)  # noqa: E731
        return GroundLayout(self.heading, col(0, np.float64), col(1, np.float64), col(2, np.float64),
                            col(3, np.float64), col(4, np.int64), col(5, np.float64), col(6, np.int64),
                            col(7, np.float64), col(8, np.float64),
                            default_reflectivity=self.terrain_refl, dash_along_v=col(9, bool))


def _pieces(a: float, b: float, n: float) -> list[tuple[float, float]]:
    k = max(1, math.ceil((b - a) / n))
    e = np.linspace(a, b, k + 1)
    return [(float(e[i]), float(e[i + 1])) for i in range(k)]


def _compose_road(w: _World) -> None:
    rng = w.rng
    lane = _u(rng, 2.9, 3.6)
    # Two-way, one-way and four-lane streets. SemanticKITTI is mostly residential: its published
    # road share is 19.9 % of points, and a four-lane street in one scan in five makes the
    # synthetic road 30 %.
    kind = rng.choice(3, p=[0.62, 0.28, 0.1])
    median = None
    if kind == 0:
        w.lanes = [(0.0, 1), (lane, -1)]
    elif kind == 1:
        w.lanes = [(0.0, 1)] + ([(lane, 1)] if rng.random() < 0.4 else [])
    else:
        k = int(rng.integers(0, 2))
        med = _u(rng, 1.0, 3.0) if rng.random() < 0.7 else 0.0
        base = -k * lane
        w.lanes = [(base, 1), (base + lane, 1), (base + 2 * lane + med, -1), (base + 3 * lane + med, -1)]
        if med > 0:
            median = (base + 1.5 * lane, base + 1.5 * lane + med)
    # A shoulder or bike lane on either side (road too) keeps parked cars off the traffic lanes.
    vr = min(v for v, _ in w.lanes) - lane / 2 - (_u(rng, 0.3, 1.6) if rng.random() < 0.5 else 0.0)
    vl = max(v for v, _ in w.lanes) + lane / 2 + (_u(rng, 0.3, 1.6) if rng.random() < 0.5 else 0.0)
    w.road = (vr, vl)
    S = w.S
    road_refl = w.road_refl = _u(rng, *ROAD_REFLECTIVITY)
    w.terrain_refl = _u(rng, *TERRAIN_REFLECTIVITY)
    # Cross street.
    if rng.random() < JUNCTION_SHARE:
        near = rng.random() < JUNCTION_AT_CAR_SHARE
        sx = float(rng.choice([-1, 1])) * (_u(rng, 0.0, 8.0) if near else _u(rng, 10.0, 40.0))
        w.cross = (sx, _u(rng, 3.0, 5.5), _u(rng, 1.5, 3.5))
        gx = w.cross[1] + w.cross[2]
        w.intervals = [(-S, sx - gx), (sx + gx, S)]
    else:
        w.intervals = [(-S, S)]
    w.rect(-S, S, vr, vl, ROAD, road_refl)
    if w.cross:
        sx, hw, _ = w.cross
        w.rect(sx - hw, sx + hw, -S, S, ROAD, road_refl)
    # Markings (road id; bright paint), in some streets only: residential streets often have none,
    # and the real sets have 0.1-0.3 % of road points above 0.5 at 3-15 m (markings in every street give 3-5 %).
    paint = _u(rng, 0.55, 0.85)
    centre_line = rng.random() < MARKED_STREET_SHARE
    for i in range(len(w.lanes) - 1 if centre_line else 0):
        (va, da), (vb, db) = w.lanes[i], w.lanes[i + 1]
        vm = (va + vb) / 2 if median is None or not (va < median[0] < vb) else None
        if vm is None:
            continue
        if da != db and rng.random() < 0.5:
            w.rect(-S, S, vm - 0.06, vm + 0.06, ROAD, paint, ROAD)
        else:
            w.rect(-S, S, vm - 0.06, vm + 0.06, ROAD, paint, ROAD, period=9.0, duty=3.0)
    if rng.random() < MARKED_STREET_SHARE / 2:
        for v in (vr + 0.25, vl - 0.25):
            w.rect(-S, S, v - 0.06, v + 0.06, ROAD, paint, ROAD)
    if median is not None:
        sem = OTHER_GROUND if rng.random() < 0.25 else TERRAIN
        for a, b in w.intervals:
            w.raised_box(a, b, median[0], median[1], _u(rng, 0.1, 0.16), sem, _u(rng, *TERRAIN_REFLECTIVITY), 0.05)
        if sem == TERRAIN and median[1] - median[0] > 1.6:
            for a, b in w.intervals:
                s = a + _u(rng, 0, 10)
                while s < b:
                    w.place(_tree(rng), s, sum(median) / 2, 0.0)
                    s += _u(rng, 8, 20)


def _verge_width(rng: np.random.Generator) -> float:
    """Width (m) of a lawn or verge along the sidewalk: often narrow, but wide ones are common in
    real streets, and a model that only saw narrow ones takes a wide raised lawn for a sidewalk."""
    return _u(rng, 1.0, 3.0) if rng.random() < 0.55 else _u(rng, 3.0, 9.0)


def _compose_sides(w: _World) -> None:
    rng = w.rng
    kinds = [str(rng.choice(["buildings", "gardens", "open"], p=[0.4, 0.3, 0.3])) for _ in range(2)]
    if "open" == kinds[0] == kinds[1]:
        kinds[int(rng.integers(0, 2))] = "buildings"
    parking = [rng.random() < PARKING_SIDE_SHARE, rng.random() < PARKING_SIDE_SHARE]
    parking_sem = [PARKING if rng.random() < PARKING_LANE_SHARE else ROAD for _ in range(2)]
    if rng.random() < PARKING_LANE_SHARE and not any(parking[i] and parking_sem[i] == PARKING for i in range(2)):
        i = 0 if rng.random() < 0.7 else 1
        parking[i], parking_sem[i] = True, PARKING
    grass = [rng.random() < 0.6, rng.random() < 0.6]
    if kinds == ["buildings", "buildings"] and not any(grass):
        grass[int(rng.integers(0, 2))] = True
    for i, sgn in enumerate((-1, 1)):
        edge = w.road[0] if sgn < 0 else w.road[1]
        pos = edge
        pk = None
        if parking[i]:
            pw = _u(rng, 2.0, 2.6)
            pk = _band(pos, pos + sgn * pw)
            pos += sgn * pw
        curb = _u(rng, 0.09, 0.16)
        gr = None
        grass_first = grass[i] and rng.random() < 0.6
        if grass_first:
            g = _verge_width(rng)
            gr = _band(pos, pos + sgn * g)
            pos += sgn * g
        sw = _u(rng, *SIDEWALK_WIDTH)
        swb = _band(pos, pos + sgn * sw)
        pos += sgn * sw
        if grass[i] and not grass_first:
            g = _verge_width(rng)
            gr = _band(pos, pos + sgn * g)
            pos += sgn * g
        w.sides.append(_Side(sgn, edge, pk, parking_sem[i], swb, gr, curb, pos, kinds[i]))
    refl_sw = w.sidewalk_refl = _u(rng, *SIDEWALK_REFLECTIVITY)
    refl_pk = w.road_refl + _u(rng, 0.08, 0.16)  # paving stones: brighter than asphalt
    refl_t = _u(rng, *TERRAIN_REFLECTIVITY)
    for sd in w.sides:
        for a, b in w.intervals:
            if sd.parking:
                w.rect(a, b, sd.parking[0], sd.parking[1], sd.parking_sem,
                       refl_pk if sd.parking_sem == PARKING else w.road_refl)
            w.raised_box(a, b, sd.sidewalk[0], sd.sidewalk[1], sd.curb, SIDEWALK, refl_sw)
            if sd.grass:
                # Lawns and verges: level with the curb or banked above it.
                w.raised_box(a, b, sd.grass[0], sd.grass[1], sd.curb + _u(rng, -0.05, 0.3), TERRAIN, refl_t, 0.08)
    if w.cross:
        sx, hw, sww = w.cross
        for sd in w.sides:
            v_in = sd.curb_v
            for sgn_s in (-1, 1):
                s0, s1 = sx + sgn_s * hw, sx + sgn_s * (hw + sww)
                w.raised_box(min(s0, s1), max(s0, s1), v_in, sd.sgn * w.S, sd.curb, SIDEWALK, refl_sw)


def _fill_frontage(w: _World) -> None:
    rng = w.rng
    for sd in w.sides:
        for a, b in w.intervals:
            if b - a < 4:
                continue
            if sd.kind != "open" and rng.random() < FRONT_BUSHES_SHARE:
                _bush_row(w, sd, a, b)
            if sd.kind == "buildings":
                _buildings(w, sd, a, b)
            elif sd.kind == "gardens":
                _gardens(w, sd, a, b)
            else:
                _open(w, sd, a, b)
    # Along the cross street: a few trees, hedges and buildings set back.
    if w.cross:
        sx, hw, sww = w.cross
        for sgn_s in (-1, 1):
            s_edge = sx + sgn_s * (hw + sww)
            for sd in w.sides:
                v = sd.out(sd.front, _u(rng, 2, 6))
                while abs(v) < w.S:
                    m = _tree(rng) if rng.random() < 0.6 else _bush(rng)
                    w.place(m, s_edge + sgn_s * _u(rng, 1.0, 3.0), v, 0.0)
                    v = sd.out(v, _u(rng, 6, 15))


def _bush_row(w: _World, sd: _Side, a: float, b: float) -> None:
    """A hedge or shrubs 1-3 m apart along the back of the sidewalk (placed before the frontage,
    so that they take their spots first)."""
    rng = w.rng
    v = sd.out(sd.front, _u(rng, 0.5, 1.2))
    if rng.random() < 0.5:
        _hedge(w, a, b, v)
        return
    s = a + _u(rng, 0, 3)
    while s < b - 1:
        w.place(_bush(rng), s, v, _u(rng, 0, math.pi), margin=0.0)
        s += _u(rng, 1.0, 3.0)


def _building(w: _World, s0: float, s1: float, v_near: float, sgn: int, depth: float, height: float,
              refl: float, bays: bool = True) -> None:
    rng = w.rng
    m = _Model((_bx(0, 0, -0.2, height, (s1 - s0) / 2, depth / 2, BUILDING, refl, 0.05),), (s1 - s0) / 2,
               depth / 2, False)
    w.place(m, (s0 + s1) / 2, v_near + sgn * depth / 2, float(rng.normal(0, 0.01)), margin=0.0, force=True,
            z=GROUND_Z)
    for _ in range(int(rng.integers(0, 3)) if bays else 0):  # bays, porches, balconies
        L = _u(rng, 1.5, min(5.0, s1 - s0))
        sc = _u(rng, s0 + L / 2, s1 - L / 2) if s1 - s0 > L else (s0 + s1) / 2
        d = _u(rng, 0.4, 1.5)
        z0 = 0.0 if rng.random() < 0.5 else _u(rng, 2.5, 4.0)
        z1 = min(height, z0 + _u(rng, 2.5, 4.0))
        m2 = _Model((_bx(0, 0, z0, z1, L / 2, d / 2, BUILDING, refl, 0.05),), L / 2, d / 2, False)
        w.place(m2, sc, v_near - sgn * d / 2, 0.0, margin=0.0, force=True, z=GROUND_Z)


def _fence(w: _World, s0: float, s1: float, v: float, height=None) -> None:
    rng = w.rng
    h = height if height is not None else _u(rng, 0.8, 2.0)
    th = _u(rng, 0.02, 0.08)
    por = 0.0 if rng.random() < 0.5 else _u(rng, 0.2, 0.5)
    refl = _u(rng, 0.15, 0.45)
    for a, b in _pieces(s0, s1, 10.0):
        m = _Model((_bx(0, 0, 0.0, h, (b - a) / 2, th, FENCE, refl, 0.05, por),), (b - a) / 2, th, False)
        w.place(m, (a + b) / 2, v, 0.0, margin=0.0, force=True)


def _hedge(w: _World, s0: float, s1: float, v: float) -> None:
    rng = w.rng
    h, th = _u(rng, 0.8, 2.2), _u(rng, 0.3, 0.7)
    refl = _u(rng, 0.45, 0.7)
    for a, b in _pieces(s0, s1, 8.0):
        m = _Model((_bx(0, 0, 0.0, h, (b - a) / 2, th, VEGETATION, refl, 0.1, 0.1),), (b - a) / 2, th, False)
        w.place(m, (a + b) / 2, v, 0.0, margin=0.0, force=True)


def _buildings(w: _World, sd: _Side, a: float, b: float) -> None:
    rng = w.rng
    setback = 0.0 if rng.random() < 0.5 else _u(rng, 1.5, 8.0)
    if setback > 0 and rng.random() < 0.15:
        w.rect(a, b, sd.front, sd.out(sd.front, setback), OTHER_GROUND, _u(rng, 0.27, 0.42), TERRAIN)
    s = a + _u(rng, 0, 6)
    while s < b - 5:
        L = min(_u(rng, 8, 30), b - s)
        sb = max(0.0, setback + (_u(rng, -0.5, 0.5) if setback > 0 else 0.0))
        _building(w, s, s + L, sd.out(sd.front, sb), sd.sgn, _u(rng, 8, 18), _u(rng, 4, 20), _u(rng, 0.15, 0.5),
                  bays=sb > 1.6)
        # Clipped at the interval's end, so a hedge in the gap after the last building stops short
        # of the cross street.
        gap = min(0.0 if rng.random() < 0.4 else _u(rng, 1.5, 10), b - s - L)
        if gap > 1.5:
            r = rng.random()
            if r < 0.4:
                _fence(w, s + L + 0.2, s + L + gap - 0.2, sd.out(sd.front, 0.3))
            elif r < 0.75:
                w.place(_tree(rng), s + L + gap / 2, sd.out(sd.front, _u(rng, 1.5, 4)), 0.0)
            else:
                _hedge(w, s + L + 0.3, s + L + gap - 0.3, sd.out(sd.front, 0.6))
        s += L + gap
    if setback > 1.5:
        if rng.random() < 0.4:
            _fence(w, a, b, sd.out(sd.front, 0.2), _u(rng, 0.6, 1.4))
        if rng.random() < 0.5:
            _hedge(w, a, b, sd.out(sd.front, setback - 0.6))
        for _ in range(int(rng.poisson(setback * (b - a) / 8))):
            m = _bush(rng) if rng.random() < 0.7 else _tree(rng, big=False)
            w.place(m, _u(rng, a, b), sd.out(sd.front, _u(rng, 0.8, setback - 0.5)), 0.0)


def _gardens(w: _World, sd: _Side, a: float, b: float) -> None:
    rng = w.rng
    line = sd.out(sd.front, _u(rng, 0.05, 0.4))
    s = a
    while s < b - 2:
        L = min(_u(rng, 8, 25), b - s)
        if rng.random() < 0.65:
            _fence(w, s, s + L - 3.2, line)
            if rng.random() < 0.4:
                _hedge(w, s, s + L - 3.2, sd.out(line, 0.8))
        else:
            _hedge(w, s, s + L - 3.2, sd.out(line, 0.4))
        # Driveway through the gap, to the house.
        setback = _u(rng, 4, 12)
        w.rect(s + L - 3.1, s + L - 0.1, sd.front, sd.out(sd.front, setback), OTHER_GROUND,
               _u(rng, 0.27, 0.42), TERRAIN)
        if rng.random() < 0.3:
            w.place(_car(rng), s + L - 1.6, sd.out(sd.front, _u(rng, 3.0, setback - 0.5)), math.pi / 2)
        hl = _u(rng, 4, 7)
        sc = s + L / 2 - 1.5
        if L > 9:
            _building(w, sc - hl, sc + hl, sd.out(sd.front, setback), sd.sgn, _u(rng, 8, 12), _u(rng, 5, 10),
                      _u(rng, 0.2, 0.5))
        for _ in range(int(rng.poisson(12.0))):
            m = _tree(rng, big=rng.random() < 0.5) if rng.random() < 0.4 else _bush(rng)
            w.place(m, _u(rng, s, s + L - 3.5), sd.out(sd.front, _u(rng, 1.0, setback - 0.5)), 0.0)
        s += L


def _open(w: _World, sd: _Side, a: float, b: float) -> None:
    rng = w.rng
    if rng.random() < 0.6:  # a wide lawn at about the sidewalk's height before the natural ground
        width = _u(rng, 3.0, 15.0)
        w.raised_box(a, b, sd.front, sd.out(sd.front, width), sd.curb + _u(rng, -0.1, 0.3), TERRAIN,
                     _u(rng, *TERRAIN_REFLECTIVITY), 0.08)
    if rng.random() < 0.4:
        _fence(w, a, b, sd.out(sd.front, _u(rng, 0.5, 3.0)))
    for _ in range(int(rng.poisson((b - a) / 6))):
        w.place(_tree(rng), _u(rng, a, b), sd.out(sd.front, _u(rng, 1, 25)), 0.0)
    for _ in range(int(rng.poisson((b - a) / 2))):
        w.place(_bush(rng), _u(rng, a, b), sd.out(sd.front, _u(rng, 1, 20)), 0.0)
    for _ in range(int(rng.poisson(3))):  # terrain mounds, embankments
        rx, ry = _u(rng, 3, 10), _u(rng, 2, 5)
        m = _Model((_el(0, 0, -0.3, rx, ry, _u(rng, 0.5, 2.5), TERRAIN, _u(rng, *TERRAIN_REFLECTIVITY), 0.08),), rx, ry,
                   False)
        mid = (a + b) / 2  # the whole mound within the interval, not on a cross street
        w.place(m, _u(rng, min(a + rx, mid), max(b - rx, mid)), sd.out(sd.front, _u(rng, ry + 1, 25)),
                _u(rng, -0.3, 0.3), margin=0.0, force=True, z=GROUND_Z)
    if rng.random() < 0.9:  # a wall of vegetation (wood edge)
        v = sd.out(sd.front, _u(rng, 6, 22))
        s = a
        while s < b:
            r = _u(rng, 3, 6)
            if s + r > b:
                break
            m = _Model((_el(0, 0, r * 0.7, r, r, r * _u(rng, 0.8, 1.4), VEGETATION, _u(rng, 0.45, 0.7), 0.1,
                            0.2),), r, r, False)
            w.place(m, s, sd.out(v, _u(rng, -2, 2)), 0.0, margin=0.0, force=True)
            s += r * _u(rng, 1.0, 1.6)
    if rng.random() < 0.5:
        v = sd.out(sd.front, _u(rng, 20, 40))
        s = a + _u(rng, 0, 20)
        while s < b - 8:
            L = _u(rng, 8, 25)
            _building(w, s, min(s + L, b), v, sd.sgn, _u(rng, 8, 15), _u(rng, 4, 12), _u(rng, 0.15, 0.5))
            s += L + _u(rng, 5, 20)


def _furniture(w: _World) -> None:
    """Lamps, signs, street trees, clutter and parked two-wheelers along the sidewalks."""
    rng = w.rng
    for sd in w.sides:
        inner = sd.out(sd.curb_v, 0.4)
        sw_out = sd.sidewalk[1] if sd.sgn > 0 else sd.sidewalk[0]
        for a, b in w.intervals:
            s = a + _u(rng, 0, 25)
            while s < b:
                w.place(_lamp(rng), s, inner if not sd.grass else sum(sd.grass) / 2, math.pi / 2 * -sd.sgn)
                s += _u(rng, 20, 38)
            for _ in range(int(rng.poisson(0.025 * (b - a)))):
                w.place(_sign(rng), _u(rng, a, b), sd.out(sd.curb_v, 0.3), _u(rng, -math.pi, math.pi))
            for _ in range(int(rng.poisson(0.004 * (b - a)))):  # boards face the traffic, either way
                board = _sign_board(rng)
                w.place(board, _u(rng, a, b), sd.out(sd.curb_v, 0.3 + board.half_width),
                        _u(rng, -0.4, 0.4) + (math.pi if rng.random() < 0.5 else 0.0))
            if sd.grass:
                s = a + _u(rng, 0, 8)
                while s < b:
                    w.place(_tree(rng) if rng.random() < 0.7 else _bush(rng), s, sum(sd.grass) / 2, 0.0)
                    s += _u(rng, 5, 14)
            elif rng.random() < 0.8:
                s = a + _u(rng, 0, 8)
                while s < b:
                    w.place(_tree(rng, big=rng.random() < 0.7), s, sd.out(sd.curb_v, 0.8), 0.0)
                    s += _u(rng, 6, 14)
            for _ in range(int(rng.poisson(0.04 * (b - a)))):
                w.place(_clutter(rng), _u(rng, a, b), sd.out(sw_out, -0.5), 0.0)
            for _ in range(int(rng.poisson(0.02 * (b - a)))):  # bicycle racks
                _bike_rack(w, _u(rng, a, b), sd.out(sw_out, -0.9), int(rng.integers(2, 7)))
            for _ in range(int(rng.poisson(0.012 * (b - a)))):
                w.place(_motorcycle(rng), _u(rng, a, b), sd.out(sw_out, -0.8), math.pi / 2 + _u(rng, -0.3, 0.3))
    if w.cross:  # signs at the corners
        sx, hw, sww = w.cross
        for sd in w.sides:
            for sgn_s in (-1, 1):
                if rng.random() < 0.7:
                    w.place(_sign(rng), sx + sgn_s * (hw + 0.4), sd.out(sd.front, 0.5), _u(rng, -3, 3))


def _bike_rack(w: _World, s: float, v: float, n: int) -> None:
    rng = w.rng
    gap = _u(rng, 0.55, 0.8)
    for i in range(n):
        w.place(_bicycle(rng), s + i * gap, v, math.pi / 2 + _u(rng, -0.15, 0.15), margin=0.0)


def _parked(w: _World) -> None:
    """Vehicles parked bumper to bumper in the parking lanes."""
    rng = w.rng
    for sd in w.sides:
        if not sd.parking:
            continue
        vc = sum(sd.parking) / 2
        face = 0.0 if sd.sgn < 0 else math.pi
        empty = _u(rng, 0.5, 0.95)  # how full the street is varies a lot
        for a, b in w.intervals:
            s = a + _u(rng, 0, 6)
            in_row = False  # parked cars come in rows, bumper to bumper
            while s < b:
                if not in_row and rng.random() < empty:
                    s += _u(rng, 3, 16)
                    continue
                in_row = rng.random() < 0.7
                r = _u(rng, 0.3, 1.0)
                if r < 0.92:
                    m = _car(rng)
                elif r < 0.95:
                    m = _other_vehicle(rng)
                elif r < 0.97:
                    m = _truck(rng)
                else:
                    m = _motorcycle(rng)
                yaw = face + (math.pi if rng.random() < 0.1 else 0.0) + float(rng.normal(0, 0.025))
                sc = s + m.half_length
                if m.half_length > 2.8 and abs(sc) < 10 + m.half_length:
                    m = _car(rng)  # no wall of a parked truck right beside the sensor
                    sc = s + m.half_length
                if sc + m.half_length > b:
                    break
                if abs(sc) < 6 + m.half_length and rng.random() < 0.6:  # the spots beside the car are often free
                    s = sc + m.half_length + _u(rng, 0.25, 1.2)
                    continue
                w.place(m, sc, vc + _u(rng, -0.15, 0.15), yaw, margin=0.0)
                s = sc + m.half_length + _u(rng, 0.25, 1.2)


def _traffic(w: _World) -> None:
    rng = w.rng
    for v, d in w.lanes:
        for _ in range(int(rng.poisson(0.6))):
            r = rng.random()
            m = (_car(rng) if r < 0.8 else _truck(rng) if r < 0.87 else _other_vehicle(rng) if r < 0.93
                 else _motorcyclist(rng))
            s = float(rng.choice([-1, 1])) * _u(rng, 7.0 + m.half_length, 60)
            w.place(m, s, v + float(rng.normal(0, 0.2)), (0.0 if d > 0 else math.pi) + float(rng.normal(0, 0.02)),
                    margin=1.0)
    for _ in range(int(rng.poisson(1.0))):
        _a_bicyclist(w, _u(rng, -50, 50))


def _traffic_between(w: _World, s_lo: float, s_hi: float) -> None:
    """Traffic, bicyclists and pedestrians between s_lo and s_hi (m along the street) at the
    densities ``_traffic`` and ``_pedestrians`` give the +-60 m around a single scan's sensor."""
    rng = w.rng
    share = (s_hi - s_lo) / 120.0
    for v, d in w.lanes:
        for _ in range(int(rng.poisson(0.6 * share))):
            r = rng.random()
            m = (_car(rng) if r < 0.8 else _truck(rng) if r < 0.87 else _other_vehicle(rng) if r < 0.93
                 else _motorcyclist(rng))
            w.place(m, _u(rng, s_lo, s_hi), v + float(rng.normal(0, 0.2)),
                    (0.0 if d > 0 else math.pi) + float(rng.normal(0, 0.02)), margin=1.0)
    for _ in range(int(rng.poisson(share))):
        _a_bicyclist(w, _u(rng, s_lo, s_hi))
    _pedestrians(w, s_lo, s_hi, groups=rng.poisson(1.2 * share), singles=rng.poisson(2.0 * share))


def _a_bicyclist(w: _World, s: float) -> int | None:
    rng = w.rng
    if rng.random() < 0.5:
        v, yaw = w.road[0] + _u(rng, 0.5, 1.0), 0.0
    else:
        v, yaw = w.road[1] - _u(rng, 0.5, 1.0), math.pi
    if rng.random() < 0.5:  # ride along the parked cars instead
        sd = w.sides[0] if yaw == 0.0 else w.sides[1]
        if sd.parking:
            v = sd.out(sd.edge, -_u(rng, 0.5, 0.9))
    return w.place(_bicyclist(rng), s, v, yaw + float(rng.normal(0, 0.05)), margin=0.3)


def _sidewalk_spot(w: _World, sd: _Side, margin: float = 0.4) -> float:
    lo, hi = sd.sidewalk
    if hi - lo < 2 * margin:
        return (lo + hi) / 2
    return _u(w.rng, lo + margin, hi - margin)


def _pedestrians(w: _World, s_lo: float = -60, s_hi: float = 60, groups: float | None = None,
                 singles: float | None = None) -> None:
    rng = w.rng
    n_groups = int(rng.poisson(1.2)) if groups is None else int(groups)
    n_single = int(rng.poisson(2.0)) if singles is None else int(singles)
    for g in range(n_groups + n_single):
        sd = w.sides[int(rng.integers(0, 2))]
        sc, vc = _u(rng, s_lo, s_hi), _sidewalk_spot(w, sd)
        if g < n_groups:
            _group(w, sc, vc, int(rng.integers(2, 7)))
        else:
            w.place(_person(rng), sc, vc, _u(rng, -math.pi, math.pi))


def _group(w: _World, sc: float, vc: float, n: int) -> int:
    """Up to n persons standing close together around (sc, vc); returns how many were placed."""
    rng = w.rng
    placed = 0
    for _ in range(4 * n):
        if placed == n:
            break
        rad = 0.35 * math.sqrt(n) * math.sqrt(float(rng.random()))
        a = _u(rng, 0, 2 * math.pi)
        if w.place(_person(rng), sc + rad * math.cos(a) * 1.6, vc + rad * math.sin(a), _u(rng, -math.pi, math.pi),
                   margin=0.02) is not None:
            placed += 1
    return placed


def _tries(w: _World, cls: int) -> int:
    """Spots to try for the guaranteed thing of class ``cls``: none when the street holds no such
    thing (``_World.place`` would refuse every one)."""
    return 0 if cls in w.absent else 20


def _guaranteed(w: _World, s_centre: float = 0.0) -> None:
    """One of each thing class the street holds close to the sensor (placed first, so that the
    spot is free), or close to ``s_centre`` on a drive's path."""
    rng = w.rng
    near = lambda: s_centre + float(rng.choice([-1, 1])) * _u(rng, 7.0, 30.0)  # noqa: E731
    for _ in range(_tries(w, PERSON)):
        sd = w.sides[int(rng.integers(0, 2))]
        if _group(w, near(), _sidewalk_spot(w, sd), int(rng.integers(3, 7))) >= 2:
            break
    for _ in range(_tries(w, BICYCLIST)):
        if _a_bicyclist(w, near()) is not None:
            break
    for cls in (TRUCK, OTHER_VEHICLE, MOTORCYCLIST, CAR):
        for _ in range(_tries(w, cls)):
            v, d = w.lanes[int(rng.integers(0, len(w.lanes)))]
            m = THING_MODELS[cls](rng)
            s = s_centre + float(rng.choice([-1, 1])) * _u(rng, 7.0 + m.half_length, 30.0 + m.half_length)
            if w.place(m, s, v + float(rng.normal(0, 0.2)),
                       (0.0 if d > 0 else math.pi) + float(rng.normal(0, 0.02)), margin=0.8) is not None:
                break
    for cls in (BICYCLE, MOTORCYCLE):
        for _ in range(_tries(w, cls)):
            sd = w.sides[int(rng.integers(0, 2))]
            v = sd.out(sd.curb_v, 0.6)
            if w.place(THING_MODELS[cls](rng), near(), v, _u(rng, -0.3, 0.3) + (math.pi if rng.random() < 0.5
                                                                                 else 0.0)) is not None:
                break
    for _ in range(20):  # a sign post near the sensor
        sd = w.sides[int(rng.integers(0, 2))]
        if w.place(_sign(rng), near(), sd.out(sd.curb_v, 0.3), _u(rng, -3, 3)) is not None:
            break


def _compose(rng: np.random.Generator, ego_path: tuple[float, float] | None = None) -> _World:
    """The street around the sensor at the origin; with ``ego_path`` = (s0, s1), metres along the
    street, one long enough for the sensor to drive from s0 to s1 in its lane, kept free for it."""
    w = _World(rng=rng, heading=float(rng.normal(0, 0.05)))
    if ego_path is not None:
        w.S = _World.S + max(abs(ego_path[0]), abs(ego_path[1]))
        w.occ = _Occupancy(w.S + 15.0)
    w.salt = int(rng.integers(0, 2**62))
    w.absent = frozenset(c for c, p in RARE_THING_RATES.items() if rng.random() >= p)
    # The ego vehicle, with room ahead and behind it in its lane (over its whole path on a drive).
    if ego_path is None:
        w.occ.place(-0.5, 0.0, 0.0, 5.5, 1.0, force=True)
    else:
        w.occ.place((ego_path[0] + ego_path[1]) / 2 - 0.5, 0.0, 0.0, (ego_path[1] - ego_path[0]) / 2 + 5.5, 1.0,
                    force=True)
    _compose_road(w)
    _compose_sides(w)
    _fill_frontage(w)
    _furniture(w)
    _guaranteed(w)
    _parked(w)
    _traffic(w)
    _pedestrians(w)
    # The ego vehicle's roof: swallows the lowest beams close to the car.
    w.b.add(BOX, (-0.3, 0.0, -0.54), (0.7, 0.78, 0.12), 0.0, 0.0, SEM_ABSORB, 0, 0.0, 0.0)
    w.b.add(PLANE, (0.0, 0.0, GROUND_Z), (0.0, 0.0, 0.0), 0.0, 0.0, SEM_GROUND, 0, 0.0, 0.02)
    return w


# ----------------------------------------------------------------------------- class guarantee

