"""Turns at junctions for drives: the cross street's arm the drive turns into, and the turn's path.

A drive whose path reaches its street's cross street turns into it in ``TURN_SHARE`` of the cases,
left or right (the other way where the first cannot be driven). The turn is a quarter circle
tangent to the ego's lane before and to the arm's right-hand lane after it, of a radius drawn
from ``TURN_RADIUS`` and cut down to what clears the inner kerb corner (a right turn out of a
narrow street is tight: down to ``MIN_TURN_RADIUS``); the ego brakes to 3-6 m/s for it, less where
the radius asks for it (``LATERAL_ACCEL``).

The arm (``compose_arm``) is a street of its own, built by the same code as the main street: its
road and sidewalks are the cross street's, with parking lanes where it is wide enough, verges,
frontage (buildings, gardens or open land), street furniture, parked cars, traffic, cyclists and
pedestrians, far enough along for the rest of the drive. It keeps off everything the main street
placed (the corner lots are the main street's) and paints its ground into the main street's layout.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from scan.synth.objects import Occupancy
from scan.synth.scene import PARKING, ROAD, SIDEWALK, TERRAIN, uniform
from scan.synth.street import (MARKED_STREET_SHARE, PARKING_LANE_SHARE, StreetSide, StreetWorld, band,
                               draw_verge_width, fill_frontage, place_furniture, place_guaranteed_things,
                               place_parked_vehicles, place_traffic_between)

#: Share of drives reaching a cross street that turn into it.
TURN_SHARE = 0.5
#: Range (m) of the turn radius drawn, before it is cut down to clear the kerb; the smallest kept.
TURN_RADIUS: tuple[float, float] = (8.0, 15.0)
MIN_TURN_RADIUS = 5.0
#: Range (m/s) of the top speed through a turn, and the lateral acceleration (m/s^2) it keeps under.
TURN_SPEED: tuple[float, float] = (3.0, 6.0)
LATERAL_ACCEL = 2.5
#: Braking (m/s^2) into a turn.
TURN_BRAKING = 2.0
#: Half width (m) of the ego vehicle plus the room it keeps from the kerb corner.
_CLEARANCE = 1.2
#: Share of arms that are one-way (in the ego's direction, as a drive does not turn into a one-way
#: street against its traffic); share of arm sides with a parking lane where the lanes keep
#: ``_MIN_LANE`` (m) each. A cross street is narrower than most main streets (6-11 m), so that
#: without one-way arms few would have room to park.
ONE_WAY_ARM_SHARE = 0.35
ARM_PARKING_SHARE = 0.75
_MIN_LANE = 2.7


@dataclass(frozen=True)
class Turn:
    """A turn from the main street into its cross street, in the main street's frame (s, v, m).

    side: +1 left, -1 right. The ego drives along v = 0 up to s = a0, on a quarter circle of
    ``radius`` to s = ``s_lane`` (the arm's right-hand lane), then along the arm. ``speed``: the
    top speed (m/s) on the arc.
    """

    side: int
    radius: float
    a0: float
    s_lane: float
    speed: float

    @property
    def a1(self) -> float:
        """Path length (in the units of s: metres from s = 0 on the main street) where the arc ends."""
        return self.a0 + math.pi / 2 * self.radius

    def at(self, a: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(s, v, heading against the main street) of the ego after path length a (float64[F], m,
        counted like the main street's s), float64[F] each."""
        a = np.asarray(a, dtype=np.float64)
        r, q = self.radius, self.side
        th = np.clip((a - self.a0) / r, 0.0, math.pi / 2)
        s = np.where(a <= self.a0, a, self.a0 + r * np.sin(th))
        v = q * r * (1 - np.cos(th)) + q * np.maximum(a - self.a1, 0.0)
        return s, v, q * th

    def speed_cap(self, a: float) -> float:
        """Highest speed (m/s) at path length a: braking at ``TURN_BRAKING`` to the arc, the arc's
        speed on it, free after it."""
        if a > self.a1:
            return math.inf
        return math.sqrt(self.speed ** 2 + 2 * TURN_BRAKING * max(self.a0 - a, 0.0))


def turn_speeds(speeds: np.ndarray, turn: Turn, a_start: float, dt: float) -> np.ndarray:
    """float64[F] speeds (m/s) of a drive from path length a_start that follows ``speeds`` but
    keeps under ``turn.speed_cap`` and speeds up at 2.5 m/s^2 at most after it."""
    out = np.empty_like(speeds, dtype=np.float64)
    a, prev = a_start, float(speeds[0])
    for k, v in enumerate(speeds):
        cap = turn.speed_cap(a)
        top = prev + 2.5 * dt if k else math.inf
        prev = out[k] = min(float(v), cap, top)
        a += prev * dt
    return out


def _radius_range(a: float, b: float) -> tuple[float, float] | None:
    """Radii (m) of quarter circles tangent to both lanes that keep ``_CLEARANCE`` inside the kerb
    corner, which lies ``a`` metres before the target lane (along the main street) and ``b``
    metres aside of the ego's lane: (R - a)^2 + (R - b)^2 <= (R - c)^2."""
    c = _CLEARANCE
    if a <= c or b <= c:
        return None
    mid, half = a + b - c, math.sqrt(2 * (a - c) * (b - c))
    return mid - half, mid + half


def _arm_section(rng: np.random.Generator, hw: float) -> tuple[tuple[float, float], bool]:
    """The arm's parking lane widths (m) on its right and left (0: none) and whether it is one-way
    (in the ego's direction), for its road of half width hw (m): parking where the lanes keep
    ``_MIN_LANE`` each."""
    one_way = rng.random() < ONE_WAY_ARM_SHARE
    room = 2 * hw - _MIN_LANE * (1 if one_way else 2)
    out = [0.0, 0.0]
    for i in ((0, 1) if rng.random() < 0.5 else (1, 0)):
        pw = uniform(rng, 2.0, 2.4)
        if pw <= room and rng.random() < ARM_PARKING_SHARE:
            out[i], room = pw, room - pw
    return (out[0], out[1]), one_way


def _arm_lanes(hw: float, parking: tuple[float, float], one_way: bool
               ) -> tuple[tuple[float, float], list[tuple[float, int]]]:
    """The arm's road band (v from, to; m) between its parking lanes and its lanes (v, direction)."""
    road = (-hw + parking[0], hw - parking[1])
    mid = (road[0] + road[1]) / 2
    if one_way:
        return road, [(mid, 1)]
    return road, [((road[0] + mid) / 2, 1), ((mid + road[1]) / 2, -1)]


@dataclass(frozen=True)
class TurnPlan:
    """A turn, the cross section of the arm it turns into (parking widths right, left, m; one-way)
    and the main street's s (m) where the drive starts."""

    turn: Turn
    parking: tuple[float, float]
    one_way: bool
    start: float


def _inner_corners(w: StreetWorld, q: int) -> list[tuple[float, float]]:
    """(s, |v|) of the corners a turn to side q must pass outside of: the kerb's and, on a street
    with a raised median, the median's end."""
    assert w.cross is not None
    sx, hw, sww = w.cross
    out = [(sx - hw, abs(w.sides[1 if q > 0 else 0].curb_v))]
    for _, s1, v0, v1, _ in w.raised:  # medians: slabs within the road, on the turn's side
        if w.road[0] < v0 and v1 < w.road[1] and abs(s1 - (sx - hw - sww)) < 1e-6 and q * (v0 + v1) > 0:
            out.append((sx - hw - sww, v0 if q > 0 else -v1))
    return out


def plan_turn(w: StreetWorld, rng: np.random.Generator, length: float) -> TurnPlan | None:
    """The turn of a drive of ``length`` metres along v = 0 into ``w``'s cross street, or None (no
    cross street, a straight drive, or no turn that fits). The drive starts where it reaches the
    arc after 10-40 % of its length."""
    if w.cross is None or rng.random() >= TURN_SHARE:
        return None
    share = uniform(rng, 0.1, 0.4)
    sx, hw, _ = w.cross
    parking, one_way = _arm_section(rng, hw)
    lane = _arm_lanes(hw, parking, one_way)[1][0][0]  # the lane the ego turns into, arm frame v
    r_draw, speed = uniform(rng, *TURN_RADIUS), uniform(rng, *TURN_SPEED)
    for q in ((1, -1) if rng.random() < 0.5 else (-1, 1)):
        s_lane = sx - q * lane
        lo, hi = MIN_TURN_RADIUS, math.inf
        for s_c, v_c in _inner_corners(w, q):
            rr = _radius_range(s_lane - s_c, v_c)
            lo, hi = (lo, -math.inf) if rr is None else (max(lo, rr[0]), min(hi, rr[1]))
        if hi < lo:
            continue
        r = min(max(r_draw, lo), hi)
        turn = Turn(q, r, s_lane - r, s_lane, min(speed, math.sqrt(LATERAL_ACCEL * r)))
        start = turn.a0 - max(share * length, 3.0)
        # Past the arc by 5 m at least, and 40 m of street behind the start.
        if start + length > turn.a1 + 5.0 and start > -(w.S - 40.0):
            return TurnPlan(turn, parking, one_way, start)
    return None


def compose_arm(w: StreetWorld, rng: np.random.Generator, plan: TurnPlan, length: float) -> StreetWorld:
    """The arm of ``w``'s cross street that ``plan`` turns into, ``length`` metres of drive past
    the junction and the view beyond (see the module). Its things go into ``w``'s builder."""
    assert w.cross is not None
    sx, hw, sww = w.cross
    q = plan.turn.side
    arm = StreetWorld(rng=rng, heading=w.heading + q * math.pi / 2, b=w.b, origin=w.world(sx, 0.0), base=w,
                 salt=w.salt, road_refl=w.road_refl, terrain_refl=w.terrain_refl, absent=w.absent,
                 sidewalk_refl=w.sidewalk_refl)
    arm.S = StreetWorld.S + length
    arm.occ = Occupancy(arm.S + 15.0)
    main_side = w.sides[1 if q > 0 else 0]
    mouth, start = abs(main_side.curb_v), abs(main_side.front)  # arm s of the main kerb, of its frontage
    pr, pl = plan.parking
    arm.road, arm.lanes = _arm_lanes(hw, plan.parking, plan.one_way)
    arm.occ.place((mouth + arm.S) / 2, arm.lanes[0][0], 0.0, (arm.S - mouth) / 2 + 5.0, 1.0, force=True)
    if arm.S > w.S:  # the cross street goes on past the main street's extent
        arm.rect(w.S, arm.S, -hw, hw, ROAD, w.road_refl)
    refl_pk = w.road_refl + uniform(rng, 0.08, 0.16)
    for sgn, pw in ((-1, pr), (1, pl)):
        edge, kerb = sgn * (hw - pw), sgn * hw
        parking_sem = PARKING if rng.random() < PARKING_LANE_SHARE else ROAD
        if pw > 0:
            arm.rect(mouth, arm.S, edge, kerb, parking_sem, refl_pk if parking_sem == PARKING else w.road_refl)
        if arm.S > w.S:
            arm.raised_box(w.S, arm.S, kerb, kerb + sgn * sww, main_side.curb, SIDEWALK, w.sidewalk_refl)
        front, grass = kerb + sgn * sww, None
        if rng.random() < 0.4:
            g = draw_verge_width(rng)
            grass = band(front, front + sgn * g)
            arm.raised_box(start, arm.S, grass[0], grass[1], main_side.curb + uniform(rng, -0.05, 0.3), TERRAIN,
                           w.terrain_refl, 0.08)
            front += sgn * g
        kind = str(rng.choice(["buildings", "gardens", "open"], p=[0.4, 0.3, 0.3]))
        arm.sides.append(StreetSide(sgn, edge, band(edge, kerb) if pw > 0 else None, parking_sem,
                               band(kerb, kerb + sgn * sww), grass, main_side.curb, front, kind))
    if not plan.one_way and rng.random() < MARKED_STREET_SHARE:
        mid = sum(arm.road) / 2
        arm.rect(mouth, arm.S, mid - 0.06, mid + 0.06, ROAD, uniform(rng, 0.55, 0.85), ROAD, period=9.0, duty=3.0)
    arm.intervals = [(start, arm.S)]
    fill_frontage(arm)
    place_furniture(arm)
    for c in np.arange(start + 25.0, arm.S - 20.0, 60.0):
        place_guaranteed_things(arm, float(c))
    place_parked_vehicles(arm)
    place_traffic_between(arm, mouth, arm.S)
    return arm
