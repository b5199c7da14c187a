"""The street world: road, lanes, parking, sidewalks, frontage, furniture, parked and moving things.

Where the numbers come from: the inline numbers are dimensions in metres (and a few shares) of
ordinary residential streets, each drawn uniformly from a range set by hand around common
street-design values (the named ranges below: lanes, parking lanes, kerbs, the cross street), not
measured. The ones that were compared with the real scans (the SemanticKITTI sample and KITTI-360:
class shares, lateral class profiles, intensity medians) and moved the model's real-data figures
are the named constants below, each with what it was compared with.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from scan.synth.objects import (THING_MODELS, Model, Occupancy, SceneBuilder, bicycle_model, bicyclist_model, box_part,
                                bush_model, car_model, clutter_model, ellipsoid_part, lamp_model, motorcycle_model,
                                motorcyclist_model, other_vehicle_model, person_model, sign_board_model, sign_model,
                                tree_model, truck_model)
from scan.synth.scene import (
    BICYCLE, BOX, BUILDING, CAR, FENCE, GROUND_Z, GroundLayout, MOTORCYCLE, MOTORCYCLIST,
    OTHER_GROUND, OTHER_VEHICLE, PARKING, PLANE, ROAD, SEM_ABSORB, SEM_GROUND, SIDEWALK, TERRAIN,
    BICYCLIST, PERSON, TRUCK, VEGETATION, uniform,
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
#: Ranges (m) of a traffic lane's width, a parking lane's width and a kerb's height.
LANE_WIDTH: tuple[float, float] = (2.9, 3.6)
PARKING_LANE_WIDTH: tuple[float, float] = (2.0, 2.6)
KERB_HEIGHT: tuple[float, float] = (0.09, 0.16)
#: Ranges (m) of the cross street's road half width and of its sidewalks' width.
CROSS_ROAD_HALF_WIDTH: tuple[float, float] = (3.0, 5.5)
CROSS_SIDEWALK_WIDTH: tuple[float, float] = (1.5, 3.5)

@dataclass
class StreetSide:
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


def band(a: float, b: float) -> tuple[float, float]:
    return (min(a, b), max(a, b))


@dataclass
class StreetWorld:
    """The street being built (all placement is in the street frame: s along, v across)."""

    rng: np.random.Generator
    heading: float
    b: SceneBuilder = field(default_factory=SceneBuilder)
    occ: Occupancy = field(default_factory=Occupancy)
    rects: list[tuple] = field(default_factory=list)
    raised: list[tuple[float, float, float, float, float]] = field(default_factory=list)
    lanes: list[tuple[float, int]] = field(default_factory=list)
    road: tuple[float, float] = (0.0, 0.0)
    sides: list[StreetSide] = field(default_factory=list)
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
    base: StreetWorld | None = None

    S = 85.0  # half extent (m) of a single scan's street: the sensor's 80 m range and a margin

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

    def raised_box(self, s0, s1, v0, v1, top, sem, refl, texture=0.03) -> None:
        """A slab from below the ground to ``top`` metres above it (sidewalks, islands, lawns)."""
        v0, v1 = min(v0, v1), max(v0, v1)
        for a, b in _pieces(s0, s1, 12.0):
            x, y = self.world((a + b) / 2, (v0 + v1) / 2)
            self.b.add(BOX, (x, y, GROUND_Z + (top - 0.3) / 2), ((b - a) / 2, (v1 - v0) / 2, (top + 0.3) / 2),
                       self.heading, 0.0, sem, 0, refl, texture)
        self.raised.append((s0, s1, v0, v1, GROUND_Z + top))

    def place(self, model: Model, s: float, v: float, yaw: float, margin=0.1, force=False,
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


def _compose_road(w: StreetWorld) -> None:
    rng = w.rng
    lane = uniform(rng, *LANE_WIDTH)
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
        med = uniform(rng, 1.0, 3.0) if rng.random() < 0.7 else 0.0
        base = -k * lane
        w.lanes = [(base, 1), (base + lane, 1), (base + 2 * lane + med, -1), (base + 3 * lane + med, -1)]
        if med > 0:
            median = (base + 1.5 * lane, base + 1.5 * lane + med)
    # A shoulder or bike lane on either side (road too) keeps parked cars off the traffic lanes.
    vr = min(v for v, _ in w.lanes) - lane / 2 - (uniform(rng, 0.3, 1.6) if rng.random() < 0.5 else 0.0)
    vl = max(v for v, _ in w.lanes) + lane / 2 + (uniform(rng, 0.3, 1.6) if rng.random() < 0.5 else 0.0)
    w.road = (vr, vl)
    S = w.S
    road_refl = w.road_refl = uniform(rng, *ROAD_REFLECTIVITY)
    w.terrain_refl = uniform(rng, *TERRAIN_REFLECTIVITY)
    # Cross street.
    if rng.random() < JUNCTION_SHARE:
        near = rng.random() < JUNCTION_AT_CAR_SHARE
        sx = float(rng.choice([-1, 1])) * (uniform(rng, 0.0, 8.0) if near else uniform(rng, 10.0, 40.0))
        w.cross = (sx, uniform(rng, *CROSS_ROAD_HALF_WIDTH), uniform(rng, *CROSS_SIDEWALK_WIDTH))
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
    paint = uniform(rng, 0.55, 0.85)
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
            w.raised_box(a, b, median[0], median[1], uniform(rng, 0.1, 0.16), sem, uniform(rng, *TERRAIN_REFLECTIVITY),
                         0.05)
        if sem == TERRAIN and median[1] - median[0] > 1.6:
            for a, b in w.intervals:
                s = a + uniform(rng, 0, 10)
                while s < b:
                    w.place(tree_model(rng), s, sum(median) / 2, 0.0)
                    s += uniform(rng, 8, 20)


def draw_verge_width(rng: np.random.Generator) -> float:
    """Width (m) of a lawn or verge along the sidewalk: often narrow, but wide ones are common in
    real streets, and a model that only saw narrow ones takes a wide raised lawn for a sidewalk."""
    return uniform(rng, 1.0, 3.0) if rng.random() < 0.55 else uniform(rng, 3.0, 9.0)


def _compose_sides(w: StreetWorld) -> None:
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
            pw = uniform(rng, *PARKING_LANE_WIDTH)
            pk = band(pos, pos + sgn * pw)
            pos += sgn * pw
        curb = uniform(rng, *KERB_HEIGHT)
        gr = None
        grass_first = grass[i] and rng.random() < 0.6
        if grass_first:
            g = draw_verge_width(rng)
            gr = band(pos, pos + sgn * g)
            pos += sgn * g
        sw = uniform(rng, *SIDEWALK_WIDTH)
        swb = band(pos, pos + sgn * sw)
        pos += sgn * sw
        if grass[i] and not grass_first:
            g = draw_verge_width(rng)
            gr = band(pos, pos + sgn * g)
            pos += sgn * g
        w.sides.append(StreetSide(sgn, edge, pk, parking_sem[i], swb, gr, curb, pos, kinds[i]))
    refl_sw = w.sidewalk_refl = uniform(rng, *SIDEWALK_REFLECTIVITY)
    refl_pk = w.road_refl + uniform(rng, 0.08, 0.16)  # paving stones: brighter than asphalt
    refl_t = uniform(rng, *TERRAIN_REFLECTIVITY)
    for sd in w.sides:
        for a, b in w.intervals:
            if sd.parking:
                w.rect(a, b, sd.parking[0], sd.parking[1], sd.parking_sem,
                       refl_pk if sd.parking_sem == PARKING else w.road_refl)
            w.raised_box(a, b, sd.sidewalk[0], sd.sidewalk[1], sd.curb, SIDEWALK, refl_sw)
            if sd.grass:
                # Lawns and verges: level with the curb or banked above it.
                w.raised_box(a, b, sd.grass[0], sd.grass[1], sd.curb + uniform(rng, -0.05, 0.3), TERRAIN, refl_t, 0.08)
    if w.cross:
        sx, hw, sww = w.cross
        for sd in w.sides:
            v_in = sd.curb_v
            for sgn_s in (-1, 1):
                s0, s1 = sx + sgn_s * hw, sx + sgn_s * (hw + sww)
                w.raised_box(min(s0, s1), max(s0, s1), v_in, sd.sgn * w.S, sd.curb, SIDEWALK, refl_sw)


def fill_frontage(w: StreetWorld) -> None:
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
                v = sd.out(sd.front, uniform(rng, 2, 6))
                while abs(v) < w.S:
                    m = tree_model(rng) if rng.random() < 0.6 else bush_model(rng)
                    w.place(m, s_edge + sgn_s * uniform(rng, 1.0, 3.0), v, 0.0)
                    v = sd.out(v, uniform(rng, 6, 15))


def _bush_row(w: StreetWorld, sd: StreetSide, a: float, b: float) -> None:
    """A hedge or shrubs 1-3 m apart along the back of the sidewalk (placed before the frontage,
    so that they take their spots first)."""
    rng = w.rng
    v = sd.out(sd.front, uniform(rng, 0.5, 1.2))
    if rng.random() < 0.5:
        _hedge(w, a, b, v)
        return
    s = a + uniform(rng, 0, 3)
    while s < b - 1:
        w.place(bush_model(rng), s, v, uniform(rng, 0, math.pi), margin=0.0)
        s += uniform(rng, 1.0, 3.0)


def _building(w: StreetWorld, s0: float, s1: float, v_near: float, sgn: int, depth: float, height: float,
              refl: float, bays: bool = True) -> None:
    rng = w.rng
    m = Model((box_part(0, 0, -0.2, height, (s1 - s0) / 2, depth / 2, BUILDING, refl, 0.05),), (s1 - s0) / 2,
               depth / 2, False)
    w.place(m, (s0 + s1) / 2, v_near + sgn * depth / 2, float(rng.normal(0, 0.01)), margin=0.0, force=True,
            z=GROUND_Z)
    for _ in range(int(rng.integers(0, 3)) if bays else 0):  # bays, porches, balconies
        L = uniform(rng, 1.5, min(5.0, s1 - s0))
        sc = uniform(rng, s0 + L / 2, s1 - L / 2) if s1 - s0 > L else (s0 + s1) / 2
        d = uniform(rng, 0.4, 1.5)
        z0 = 0.0 if rng.random() < 0.5 else uniform(rng, 2.5, 4.0)
        z1 = min(height, z0 + uniform(rng, 2.5, 4.0))
        m2 = Model((box_part(0, 0, z0, z1, L / 2, d / 2, BUILDING, refl, 0.05),), L / 2, d / 2, False)
        w.place(m2, sc, v_near - sgn * d / 2, 0.0, margin=0.0, force=True, z=GROUND_Z)


def _fence(w: StreetWorld, s0: float, s1: float, v: float, height=None) -> None:
    rng = w.rng
    h = height if height is not None else uniform(rng, 0.8, 2.0)
    th = uniform(rng, 0.02, 0.08)
    porosity = 0.0 if rng.random() < 0.5 else uniform(rng, 0.2, 0.5)
    refl = uniform(rng, 0.15, 0.45)
    for a, b in _pieces(s0, s1, 10.0):
        m = Model((box_part(0, 0, 0.0, h, (b - a) / 2, th, FENCE, refl, 0.05, porosity),), (b - a) / 2, th, False)
        w.place(m, (a + b) / 2, v, 0.0, margin=0.0, force=True)


def _hedge(w: StreetWorld, s0: float, s1: float, v: float) -> None:
    rng = w.rng
    h, th = uniform(rng, 0.8, 2.2), uniform(rng, 0.3, 0.7)
    refl = uniform(rng, 0.45, 0.7)
    for a, b in _pieces(s0, s1, 8.0):
        m = Model((box_part(0, 0, 0.0, h, (b - a) / 2, th, VEGETATION, refl, 0.1, 0.1),), (b - a) / 2, th, False)
        w.place(m, (a + b) / 2, v, 0.0, margin=0.0, force=True)


def _buildings(w: StreetWorld, sd: StreetSide, a: float, b: float) -> None:
    rng = w.rng
    setback = 0.0 if rng.random() < 0.5 else uniform(rng, 1.5, 8.0)
    if setback > 0 and rng.random() < 0.15:
        w.rect(a, b, sd.front, sd.out(sd.front, setback), OTHER_GROUND, uniform(rng, 0.27, 0.42), TERRAIN)
    s = a + uniform(rng, 0, 6)
    while s < b - 5:
        L = min(uniform(rng, 8, 30), b - s)
        sb = max(0.0, setback + (uniform(rng, -0.5, 0.5) if setback > 0 else 0.0))
        _building(w, s, s + L, sd.out(sd.front, sb), sd.sgn, uniform(rng, 8, 18), uniform(rng, 4, 20),
                  uniform(rng, 0.15, 0.5), bays=sb > 1.6)
        # Clipped at the interval's end, so a hedge in the gap after the last building stops short
        # of the cross street.
        gap = min(0.0 if rng.random() < 0.4 else uniform(rng, 1.5, 10), b - s - L)
        if gap > 1.5:
            r = rng.random()
            if r < 0.4:
                _fence(w, s + L + 0.2, s + L + gap - 0.2, sd.out(sd.front, 0.3))
            elif r < 0.75:
                w.place(tree_model(rng), s + L + gap / 2, sd.out(sd.front, uniform(rng, 1.5, 4)), 0.0)
            else:
                _hedge(w, s + L + 0.3, s + L + gap - 0.3, sd.out(sd.front, 0.6))
        s += L + gap
    if setback > 1.5:
        if rng.random() < 0.4:
            _fence(w, a, b, sd.out(sd.front, 0.2), uniform(rng, 0.6, 1.4))
        if rng.random() < 0.5:
            _hedge(w, a, b, sd.out(sd.front, setback - 0.6))
        for _ in range(int(rng.poisson(setback * (b - a) / 8))):
            m = bush_model(rng) if rng.random() < 0.7 else tree_model(rng, big=False)
            w.place(m, uniform(rng, a, b), sd.out(sd.front, uniform(rng, 0.8, setback - 0.5)), 0.0)


def _gardens(w: StreetWorld, sd: StreetSide, a: float, b: float) -> None:
    rng = w.rng
    line = sd.out(sd.front, uniform(rng, 0.05, 0.4))
    s = a
    while s < b - 2:
        L = min(uniform(rng, 8, 25), b - s)
        if rng.random() < 0.65:
            _fence(w, s, s + L - 3.2, line)
            if rng.random() < 0.4:
                _hedge(w, s, s + L - 3.2, sd.out(line, 0.8))
        else:
            _hedge(w, s, s + L - 3.2, sd.out(line, 0.4))
        # Driveway through the gap, to the house.
        setback = uniform(rng, 4, 12)
        w.rect(s + L - 3.1, s + L - 0.1, sd.front, sd.out(sd.front, setback), OTHER_GROUND,
               uniform(rng, 0.27, 0.42), TERRAIN)
        if rng.random() < 0.3:
            w.place(car_model(rng), s + L - 1.6, sd.out(sd.front, uniform(rng, 3.0, setback - 0.5)), math.pi / 2)
        hl = uniform(rng, 4, 7)
        sc = s + L / 2 - 1.5
        if L > 9:
            _building(w, sc - hl, sc + hl, sd.out(sd.front, setback), sd.sgn, uniform(rng, 8, 12), uniform(rng, 5, 10),
                      uniform(rng, 0.2, 0.5))
        for _ in range(int(rng.poisson(12.0))):
            m = tree_model(rng, big=rng.random() < 0.5) if rng.random() < 0.4 else bush_model(rng)
            w.place(m, uniform(rng, s, s + L - 3.5), sd.out(sd.front, uniform(rng, 1.0, setback - 0.5)), 0.0)
        s += L


def _open(w: StreetWorld, sd: StreetSide, a: float, b: float) -> None:
    rng = w.rng
    if rng.random() < 0.6:  # a wide lawn at about the sidewalk's height before the natural ground
        width = uniform(rng, 3.0, 15.0)
        w.raised_box(a, b, sd.front, sd.out(sd.front, width), sd.curb + uniform(rng, -0.1, 0.3), TERRAIN,
                     uniform(rng, *TERRAIN_REFLECTIVITY), 0.08)
    if rng.random() < 0.4:
        _fence(w, a, b, sd.out(sd.front, uniform(rng, 0.5, 3.0)))
    for _ in range(int(rng.poisson((b - a) / 6))):
        w.place(tree_model(rng), uniform(rng, a, b), sd.out(sd.front, uniform(rng, 1, 25)), 0.0)
    for _ in range(int(rng.poisson((b - a) / 2))):
        w.place(bush_model(rng), uniform(rng, a, b), sd.out(sd.front, uniform(rng, 1, 20)), 0.0)
    for _ in range(int(rng.poisson(3))):  # terrain mounds, embankments
        rx, ry = uniform(rng, 3, 10), uniform(rng, 2, 5)
        mound = ellipsoid_part(0, 0, -0.3, rx, ry, uniform(rng, 0.5, 2.5), TERRAIN, uniform(rng, *TERRAIN_REFLECTIVITY),
                               0.08)
        m = Model((mound,), rx, ry, False)
        mid = (a + b) / 2  # the whole mound within the interval, not on a cross street
        w.place(m, uniform(rng, min(a + rx, mid), max(b - rx, mid)), sd.out(sd.front, uniform(rng, ry + 1, 25)),
                uniform(rng, -0.3, 0.3), margin=0.0, force=True, z=GROUND_Z)
    if rng.random() < 0.9:  # a wall of vegetation (wood edge)
        v = sd.out(sd.front, uniform(rng, 6, 22))
        s = a
        while s < b:
            r = uniform(rng, 3, 6)
            if s + r > b:
                break
            crown = ellipsoid_part(0, 0, r * 0.7, r, r, r * uniform(rng, 0.8, 1.4), VEGETATION, uniform(rng, 0.45, 0.7),
                                   0.1, 0.2)
            m = Model((crown,), r, r, False)
            w.place(m, s, sd.out(v, uniform(rng, -2, 2)), 0.0, margin=0.0, force=True)
            s += r * uniform(rng, 1.0, 1.6)
    if rng.random() < 0.5:
        v = sd.out(sd.front, uniform(rng, 20, 40))
        s = a + uniform(rng, 0, 20)
        while s < b - 8:
            L = uniform(rng, 8, 25)
            _building(w, s, min(s + L, b), v, sd.sgn, uniform(rng, 8, 15), uniform(rng, 4, 12), uniform(rng, 0.15, 0.5))
            s += L + uniform(rng, 5, 20)


def place_furniture(w: StreetWorld) -> None:
    """Lamps, signs, street trees, clutter and parked two-wheelers along the sidewalks."""
    rng = w.rng
    for sd in w.sides:
        inner = sd.out(sd.curb_v, 0.4)
        sw_out = sd.sidewalk[1] if sd.sgn > 0 else sd.sidewalk[0]
        for a, b in w.intervals:
            s = a + uniform(rng, 0, 25)
            while s < b:
                w.place(lamp_model(rng), s, inner if not sd.grass else sum(sd.grass) / 2, math.pi / 2 * -sd.sgn)
                s += uniform(rng, 20, 38)
            for _ in range(int(rng.poisson(0.025 * (b - a)))):
                w.place(sign_model(rng), uniform(rng, a, b), sd.out(sd.curb_v, 0.3), uniform(rng, -math.pi, math.pi))
            for _ in range(int(rng.poisson(0.004 * (b - a)))):  # boards face the traffic, either way
                board = sign_board_model(rng)
                w.place(board, uniform(rng, a, b), sd.out(sd.curb_v, 0.3 + board.half_width),
                        uniform(rng, -0.4, 0.4) + (math.pi if rng.random() < 0.5 else 0.0))
            if sd.grass:
                s = a + uniform(rng, 0, 8)
                while s < b:
                    w.place(tree_model(rng) if rng.random() < 0.7 else bush_model(rng), s, sum(sd.grass) / 2, 0.0)
                    s += uniform(rng, 5, 14)
            elif rng.random() < 0.8:
                s = a + uniform(rng, 0, 8)
                while s < b:
                    w.place(tree_model(rng, big=rng.random() < 0.7), s, sd.out(sd.curb_v, 0.8), 0.0)
                    s += uniform(rng, 6, 14)
            for _ in range(int(rng.poisson(0.04 * (b - a)))):
                w.place(clutter_model(rng), uniform(rng, a, b), sd.out(sw_out, -0.5), 0.0)
            for _ in range(int(rng.poisson(0.02 * (b - a)))):  # bicycle racks
                _bike_rack(w, uniform(rng, a, b), sd.out(sw_out, -0.9), int(rng.integers(2, 7)))
            for _ in range(int(rng.poisson(0.012 * (b - a)))):
                w.place(motorcycle_model(rng), uniform(rng, a, b), sd.out(sw_out, -0.8),
                        math.pi / 2 + uniform(rng, -0.3, 0.3))
    if w.cross:  # signs at the corners
        sx, hw, sww = w.cross
        for sd in w.sides:
            for sgn_s in (-1, 1):
                if rng.random() < 0.7:
                    w.place(sign_model(rng), sx + sgn_s * (hw + 0.4), sd.out(sd.front, 0.5), uniform(rng, -3, 3))


def _bike_rack(w: StreetWorld, s: float, v: float, n: int) -> None:
    rng = w.rng
    gap = uniform(rng, 0.55, 0.8)
    for i in range(n):
        w.place(bicycle_model(rng), s + i * gap, v, math.pi / 2 + uniform(rng, -0.15, 0.15), margin=0.0)


def place_parked_vehicles(w: StreetWorld) -> None:
    """Vehicles parked bumper to bumper in the parking lanes."""
    rng = w.rng
    for sd in w.sides:
        if not sd.parking:
            continue
        vc = sum(sd.parking) / 2
        face = 0.0 if sd.sgn < 0 else math.pi
        empty = uniform(rng, 0.5, 0.95)  # how full the street is varies a lot
        for a, b in w.intervals:
            s = a + uniform(rng, 0, 6)
            in_row = False  # parked cars come in rows, bumper to bumper
            while s < b:
                if not in_row and rng.random() < empty:
                    s += uniform(rng, 3, 16)
                    continue
                in_row = rng.random() < 0.7
                r = uniform(rng, 0.3, 1.0)
                if r < 0.92:
                    m = car_model(rng)
                elif r < 0.95:
                    m = other_vehicle_model(rng)
                elif r < 0.97:
                    m = truck_model(rng)
                else:
                    m = motorcycle_model(rng)
                yaw = face + (math.pi if rng.random() < 0.1 else 0.0) + float(rng.normal(0, 0.025))
                sc = s + m.half_length
                if m.half_length > 2.8 and abs(sc) < 10 + m.half_length:
                    m = car_model(rng)  # no wall of a parked truck right beside the sensor
                    sc = s + m.half_length
                if sc + m.half_length > b:
                    break
                if abs(sc) < 6 + m.half_length and rng.random() < 0.6:  # the spots beside the car are often free
                    s = sc + m.half_length + uniform(rng, 0.25, 1.2)
                    continue
                w.place(m, sc, vc + uniform(rng, -0.15, 0.15), yaw, margin=0.0)
                s = sc + m.half_length + uniform(rng, 0.25, 1.2)


def _traffic(w: StreetWorld) -> None:
    rng = w.rng
    for v, d in w.lanes:
        for _ in range(int(rng.poisson(0.6))):
            r = rng.random()
            m = (car_model(rng) if r < 0.8 else truck_model(rng) if r < 0.87 else other_vehicle_model(rng) if r < 0.93
                 else motorcyclist_model(rng))
            s = float(rng.choice([-1, 1])) * uniform(rng, 7.0 + m.half_length, 60)
            w.place(m, s, v + float(rng.normal(0, 0.2)), (0.0 if d > 0 else math.pi) + float(rng.normal(0, 0.02)),
                    margin=1.0)
    for _ in range(int(rng.poisson(1.0))):
        _a_bicyclist(w, uniform(rng, -50, 50))


def place_traffic_between(w: StreetWorld, s_lo: float, s_hi: float) -> None:
    """Traffic, bicyclists and pedestrians between s_lo and s_hi (m along the street) at the
    densities ``_traffic`` and ``_pedestrians`` give the +-60 m around a single scan's sensor."""
    rng = w.rng
    share = (s_hi - s_lo) / 120.0
    for v, d in w.lanes:
        for _ in range(int(rng.poisson(0.6 * share))):
            r = rng.random()
            m = (car_model(rng) if r < 0.8 else truck_model(rng) if r < 0.87 else other_vehicle_model(rng) if r < 0.93
                 else motorcyclist_model(rng))
            w.place(m, uniform(rng, s_lo, s_hi), v + float(rng.normal(0, 0.2)),
                    (0.0 if d > 0 else math.pi) + float(rng.normal(0, 0.02)), margin=1.0)
    for _ in range(int(rng.poisson(share))):
        _a_bicyclist(w, uniform(rng, s_lo, s_hi))
    _pedestrians(w, s_lo, s_hi, groups=rng.poisson(1.2 * share), singles=rng.poisson(2.0 * share))


def _a_bicyclist(w: StreetWorld, s: float) -> int | None:
    rng = w.rng
    if rng.random() < 0.5:
        v, yaw = w.road[0] + uniform(rng, 0.5, 1.0), 0.0
    else:
        v, yaw = w.road[1] - uniform(rng, 0.5, 1.0), math.pi
    if rng.random() < 0.5:  # ride along the parked cars instead
        sd = w.sides[0] if yaw == 0.0 else w.sides[1]
        if sd.parking:
            v = sd.out(sd.edge, -uniform(rng, 0.5, 0.9))
    return w.place(bicyclist_model(rng), s, v, yaw + float(rng.normal(0, 0.05)), margin=0.3)


def sidewalk_spot(w: StreetWorld, sd: StreetSide, margin: float = 0.4) -> float:
    lo, hi = sd.sidewalk
    if hi - lo < 2 * margin:
        return (lo + hi) / 2
    return uniform(w.rng, lo + margin, hi - margin)


def _pedestrians(w: StreetWorld, s_lo: float = -60, s_hi: float = 60, groups: float | None = None,
                 singles: float | None = None) -> None:
    rng = w.rng
    n_groups = int(rng.poisson(1.2)) if groups is None else int(groups)
    n_single = int(rng.poisson(2.0)) if singles is None else int(singles)
    for g in range(n_groups + n_single):
        sd = w.sides[int(rng.integers(0, 2))]
        sc, vc = uniform(rng, s_lo, s_hi), sidewalk_spot(w, sd)
        if g < n_groups:
            _group(w, sc, vc, int(rng.integers(2, 7)))
        else:
            w.place(person_model(rng), sc, vc, uniform(rng, -math.pi, math.pi))


def _group(w: StreetWorld, sc: float, vc: float, n: int) -> int:
    """Up to n persons standing close together around (sc, vc); returns how many were placed."""
    rng = w.rng
    placed = 0
    for _ in range(4 * n):
        if placed == n:
            break
        rad = 0.35 * math.sqrt(n) * math.sqrt(float(rng.random()))
        a = uniform(rng, 0, 2 * math.pi)
        if w.place(person_model(rng), sc + rad * math.cos(a) * 1.6, vc + rad * math.sin(a),
                   uniform(rng, -math.pi, math.pi), margin=0.02) is not None:
            placed += 1
    return placed


def _tries(w: StreetWorld, cls: int) -> int:
    """Spots to try for the guaranteed thing of class ``cls``: none when the street holds no such
    thing (``StreetWorld.place`` would refuse every one)."""
    return 0 if cls in w.absent else 20


def place_guaranteed_things(w: StreetWorld, s_centre: float = 0.0) -> None:
    """One of each thing class the street holds close to the sensor (placed first, so that the
    spot is free), or close to ``s_centre`` on a drive's path."""
    rng = w.rng
    near = lambda: s_centre + float(rng.choice([-1, 1])) * uniform(rng, 7.0, 30.0)  # noqa: E731
    for _ in range(_tries(w, PERSON)):
        sd = w.sides[int(rng.integers(0, 2))]
        if _group(w, near(), sidewalk_spot(w, sd), int(rng.integers(3, 7))) >= 2:
            break
    for _ in range(_tries(w, BICYCLIST)):
        if _a_bicyclist(w, near()) is not None:
            break
    for cls in (TRUCK, OTHER_VEHICLE, MOTORCYCLIST, CAR):
        for _ in range(_tries(w, cls)):
            v, d = w.lanes[int(rng.integers(0, len(w.lanes)))]
            m = THING_MODELS[cls](rng)
            s = s_centre + float(rng.choice([-1, 1])) * uniform(rng, 7.0 + m.half_length, 30.0 + m.half_length)
            if w.place(m, s, v + float(rng.normal(0, 0.2)),
                       (0.0 if d > 0 else math.pi) + float(rng.normal(0, 0.02)), margin=0.8) is not None:
                break
    for cls in (BICYCLE, MOTORCYCLE):
        for _ in range(_tries(w, cls)):
            sd = w.sides[int(rng.integers(0, 2))]
            v = sd.out(sd.curb_v, 0.6)
            if w.place(THING_MODELS[cls](rng), near(), v, uniform(rng, -0.3, 0.3) + (math.pi if rng.random() < 0.5
                                                                                 else 0.0)) is not None:
                break
    for _ in range(20):  # a sign post near the sensor
        sd = w.sides[int(rng.integers(0, 2))]
        if w.place(sign_model(rng), near(), sd.out(sd.curb_v, 0.3), uniform(rng, -3, 3)) is not None:
            break


def compose_street(rng: np.random.Generator, ego_path: tuple[float, float] | None = None) -> StreetWorld:
    """The street around the sensor at the origin; with ``ego_path`` = (s0, s1), metres along the
    street, one long enough for the sensor to drive from s0 to s1 in its lane, kept free for it."""
    w = StreetWorld(rng=rng, heading=float(rng.normal(0, 0.05)))
    if ego_path is not None:
        w.S = StreetWorld.S + max(abs(ego_path[0]), abs(ego_path[1]))
        w.occ = Occupancy(w.S + 15.0)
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
    fill_frontage(w)
    place_furniture(w)
    place_guaranteed_things(w)
    place_parked_vehicles(w)
    _traffic(w)
    _pedestrians(w)
    # The ego vehicle's roof: swallows the lowest beams close to the car.
    w.b.add(BOX, (-0.3, 0.0, -0.54), (0.7, 0.78, 0.12), 0.0, 0.0, SEM_ABSORB, 0, 0.0, 0.0)
    w.b.add(PLANE, (0.0, 0.0, GROUND_Z), (0.0, 0.0, 0.0), 0.0, 0.0, SEM_GROUND, 0, 0.0, 0.02)
    return w


# ----------------------------------------------------------------------------- class guarantee

