"""Synthetic drives: the sensor moves through one street world at 10 Hz, and the traffic moves too.

A drive composes one street (``street.compose_street``) long enough for the whole path, with the sensor's
lane kept free, and then scans it frame after frame with one calibrated sensor:

* **The ego path.** Along its lane, with a gentle sway across it (up to 0.25 m over 40-120 m) that
  turns the heading by up to ~2 degrees. The speed follows targets drawn every 2-5 s (a stop, a
  fifth of them; else 3-15 m/s), reached at 2.5 m/s^2 at most (3.5 when braking), so a drive
  holds stops, starts and cruising from 0 to 15 m/s; most drives that reach a junction stop
  before it for 2-5 s (``JUNCTION_STOP_SHARE``). Pitch and roll drift slowly around the drive's own.
* **Turns.** Half the drives through a street with a cross street turn into it, left or right,
  on a quarter circle at 3-6 m/s (``scan.synth.junction``): the drive then starts where it
  reaches the turn after 10-40 % of its length, and the cross street's arm is composed as a
  street of its own (frontage, furniture, parked cars, traffic, pedestrians) along the rest of
  the path. Whatever would stand or drive into the ego's footprint on the way is left out. The
  other drives go straight, the same as without turns (the turn draws from a stream of its own).
* **What moves.** Cars, trucks, other vehicles and motorcyclists in a traffic lane drive along it at
  the lane's speed (a stopped queue in a quarter of the lanes, else 3-14 m/s; one speed per lane,
  so nobody drives through anybody); bicyclists ride along the street at 3-7 m/s; persons standing
  alone walk along the sidewalk at 0.8-1.6 m/s (seven in ten), turned to face their way; groups
  stand. Parked vehicles, parked two-wheelers and everything else stay put.
* **Ids.** Every object keeps the instance id of the world in every frame (1..K over the drive,
  not renumbered per scan).

Poses follow the sensor frame of scan 0 (``DriveWorld.poses``); ``scan.synth.dataset`` writes them
as SemanticKITTI's camera-frame ``poses.txt`` with ``calib.txt`` (``Tr``) and ``times.txt``.
What is drawn per frame as in a single scan: the scan's start azimuth, dropout, range noise, the
ground's per-point roughness and the outliers; the ground's undulation and micro-relief are the
world's, the same in every frame. The per-scan
class guarantee of ``generate_scan`` does not apply: the world is fixed, so a frame holds the
classes its view of the street holds.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from scan.synth.generate import draw_tilt, tilt
from scan.synth.junction import Turn, TurnPlan, compose_arm, plan_turn, turn_speeds
from scan.synth.scene import (BICYCLIST, CAR, MOTORCYCLIST, OTHER_VEHICLE, PERSON, PLANE, SEM_ABSORB, SENSOR_HEIGHT,
                              TRUCK, GroundLayout, Scene, SynthScan, uniform)
from scan.synth.sensor import GroundTie, LaserCalibration, draw_calibration, make_caster, to_points
from scan.synth.sensors import SensorSpec
from scan.synth.street import StreetWorld, compose_street, place_guaranteed_things, place_traffic_between

#: Seconds between frames (10 Hz, as SemanticKITTI).
FRAME_DT = 0.1
#: Highest ego speed (m/s).
MAX_SPEED = 15.0
_VEHICLES = (CAR, TRUCK, OTHER_VEHICLE, MOTORCYCLIST)


def ego_speeds(rng: np.random.Generator, frames: int) -> np.ndarray:
    """float64[F] ego speed (m/s, 0..MAX_SPEED) at each frame: targets every 2-5 s, a fifth of them
    stops, reached at 2.5 m/s^2 (3.5 m/s^2 braking) at most."""
    v = 0.0 if rng.random() < 0.2 else uniform(rng, 0.0, MAX_SPEED)
    out = np.empty(frames)
    target, until = v, 0.0
    for k in range(frames):
        t = k * FRAME_DT
        if t >= until:
            target = 0.0 if rng.random() < 0.2 else uniform(rng, 3.0, MAX_SPEED)
            until = t + uniform(rng, 2.0, 5.0)
        dv = target - v
        v += float(np.clip(dv, -3.5 * FRAME_DT, 2.5 * FRAME_DT))
        out[k] = v
    return out


#: Share of drives crossing a junction that stop before it (at a red light or a stop sign), with
#: the car's front 0.5-2 m before the cross street's sidewalk, for 2-5 s.
JUNCTION_STOP_SHARE = 0.6


def stop_before(speeds: np.ndarray, dist: float, wait: int) -> np.ndarray | None:
    """The speeds float64[F] (m/s) of a drive that follows ``speeds`` until it must brake to stand
    ``dist`` metres from where it starts, stands ``wait`` frames, then speeds up at 2.5 m/s^2 back
    to ``speeds``; None when the drive does not reach the stop or cannot brake for it at 3.5 m/s^2."""
    out = speeds.astype(np.float64).copy()
    pos, k = 0.0, 0
    while k < out.size and out[k] ** 2 < 2 * 2.0 * max(dist - pos - out[k] * FRAME_DT, 1e-9):
        pos += out[k] * FRAME_DT
        k += 1
    if k == out.size or dist - pos <= 0:
        return None
    room = max(dist - pos - out[k] * FRAME_DT, 0.5)
    a = out[k] ** 2 / (2 * room)
    if a > 3.5:
        return None
    v = out[k]
    while k < out.size and v > 0:
        out[k] = v
        v = max(v - a * FRAME_DT, 0.0)
        k += 1
    stand = min(k + wait, out.size)
    out[k:stand] = 0.0
    for j in range(stand, out.size):
        out[j] = min(out[j - 1] + 2.5 * FRAME_DT, speeds[j])
    return out


@dataclass(frozen=True)
class _Path:
    """The ego's path in the street frame: s, v (float64[F], m) and its heading against the street
    (float64[F], radians); sway: (amplitude m, wavelength m, phase) of its sway across the lane."""

    s: np.ndarray
    v: np.ndarray
    psi: np.ndarray
    sway: tuple[float, float, float]


def _ego_path(speeds: np.ndarray, sway: tuple[float, float, float], s0: float | None = None) -> _Path:
    """From s0 along the street at ``speeds``; centred on s = 0 when s0 is None, so that the middle
    of the drive sits where a single scan's sensor would."""
    s = np.concatenate([[0.0], np.cumsum(speeds[:-1] * FRAME_DT)])
    s = s - s[-1] / 2 if s0 is None else s + s0
    amp, lam, ph = sway
    k = 2 * math.pi / lam
    v = amp * np.sin(k * s + ph)
    return _Path(s, v, np.arctan(amp * k * np.cos(k * s + ph)), sway)


def _junction_stop(w: StreetWorld, rng: np.random.Generator, speeds: np.ndarray, path: _Path
                   ) -> tuple[np.ndarray, _Path]:
    """The speeds and path of a drive that stops before the junction its path crosses
    (``JUNCTION_STOP_SHARE`` of them); unchanged otherwise."""
    if w.cross is None or rng.random() >= JUNCTION_STOP_SHARE:
        return speeds, path
    sx, hw, sww = w.cross
    line = sx - hw - sww - 2.5 - uniform(rng, 0.5, 2.0)  # the sensor rides 2.5 m behind the front bumper
    wait = round(uniform(rng, 2.0, 5.0) / FRAME_DT)
    if not path.s[0] + 3.0 < line < path.s[-1]:
        return speeds, path
    stopped = stop_before(speeds, line - float(path.s[0]), wait)
    if stopped is None:
        return speeds, path
    return stopped, _ego_path(stopped, path.sway, float(path.s[0]))


def _instance_rows(scene: Scene) -> dict[int, np.ndarray]:
    """Row indices (int64[n]) of each thing instance's primitives."""
    inst = scene.instance
    return {int(i): np.nonzero(inst == i)[0] for i in np.unique(inst[inst > 0])}


def _motion(streets: list[tuple[StreetWorld, int]], scene: Scene, rng: np.random.Generator
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict[int, np.ndarray]]:
    """(centres float64[P, 3], yaws float64[P], row velocities float64[P, 3] m/s, velocity per
    moving instance) in the scene frame; walking persons are turned to face their way. ``streets``:
    each street with the first instance id it placed (the main street first, from 1)."""
    center, yaw = scene.center.copy(), scene.yaw.copy()
    vel = np.zeros_like(center)
    rows = _instance_rows(scene)
    cls = {i: int(np.bincount(scene.semantic[r][scene.semantic[r] > 1]).argmax()) for i, r in rows.items()}
    out: dict[int, np.ndarray] = {}
    ends = [first for _, first in streets[1:]] + [math.inf]
    for (w, first), end in zip(streets, ends):
        mine = {i: r for i, r in rows.items() if first <= i < end}
        _street_motion(w, mine, cls, center, yaw, vel, out, rng)
    return center, yaw, vel, out


def _street_motion(w: StreetWorld, rows: dict[int, np.ndarray], cls: dict[int, int], center: np.ndarray,
                   yaw: np.ndarray, vel: np.ndarray, out: dict[int, np.ndarray], rng: np.random.Generator) -> None:
    """The motion of the things ``rows`` of street ``w`` (``_motion``), into center, yaw, vel and
    out in place."""
    sv = {i: w.local(center[r, :2].mean(axis=0)) for i, r in rows.items()}
    lane_speed = [0.0 if rng.random() < 0.25 else uniform(rng, 3.0, 14.0) for _ in w.lanes]
    persons = [i for i in rows if cls[i] == PERSON]
    for i, r in rows.items():
        s_dir, speed = 0.0, 0.0
        if cls[i] in _VEHICLES:
            along = (math.cos(float(yaw[r[0]]) - w.heading))
            for (lv, d), ls in zip(w.lanes, lane_speed):
                if abs(sv[i][1] - lv) < 0.8 and along * d > 0.9:
                    s_dir, speed = float(d), ls
        elif cls[i] == BICYCLIST:
            s_dir, speed = math.copysign(1.0, math.cos(float(yaw[r[0]]) - w.heading)), uniform(rng, 3.0, 7.0)
        elif cls[i] == PERSON:
            alone = all(np.hypot(*(sv[i] - sv[j])) > 1.5 for j in persons if j != i)
            if alone and rng.random() < 0.7:
                s_dir, speed = float(rng.choice([-1.0, 1.0])), uniform(rng, 0.8, 1.6)
                _face(center, yaw, r, w.heading + (0.0 if s_dir > 0 else math.pi) - float(yaw[r[0]]))
        if speed > 0:
            u = np.array([math.cos(w.heading), math.sin(w.heading), 0.0]) * s_dir * speed
            vel[r] = u
            out[i] = u


def _face(center: np.ndarray, yaw: np.ndarray, rows: np.ndarray, turn: float) -> None:
    """Turn the primitives ``rows`` by ``turn`` radians about their common centre, in place."""
    c, s = math.cos(turn), math.sin(turn)
    mid = center[rows, :2].mean(axis=0)
    d = center[rows, :2] - mid
    center[rows, 0] = mid[0] + c * d[:, 0] - s * d[:, 1]
    center[rows, 1] = mid[1] + s * d[:, 0] + c * d[:, 1]
    yaw[rows] += turn


def _populate(w: StreetWorld, s0: float, s1: float) -> None:
    """Things along the whole path as a single street has them around its sensor: the near things
    of every class the street holds every 60 m, traffic and pedestrians past the +-60 m the street
    fills."""
    for c in np.arange(s0, s1 + 30.0, 60.0):
        if abs(c) > 30.0:  # the street placed its own near s = 0
            place_guaranteed_things(w, float(c))
    for a, b in ((s0 - 60.0, -60.0), (60.0, s1 + 60.0)):
        if b > a:
            place_traffic_between(w, a, b)


def _pose(x: float, y: float, yaw: float, rot: np.ndarray, dz: float) -> np.ndarray:
    """float64[4, 4] scene-from-sensor pose: the ego at (x, y) heading yaw, its sensor tilted by
    ``rot`` (world-from-sensor) and raised dz along its own z."""
    c, s = math.cos(yaw), math.sin(yaw)
    ego = np.array([[c, -s, 0, x], [s, c, 0, y], [0, 0, 1, 0], [0, 0, 0, 1.0]])
    sensor = np.eye(4)
    sensor[:3, :3] = rot
    sensor[:3, 3] = rot @ np.array([0.0, 0.0, dz])
    return ego @ sensor


@dataclass(frozen=True)
class DriveWorld:
    """One drive: a fixed street, the moving things' velocities and the ego's path.

    poses: float64[F, 4, 4], the sensor's pose at each frame in the sensor frame of frame 0
    (a point p of scan k is ``poses[k] @ [p, 1]`` there). times: float64[F] seconds. speeds:
    float64[F] ego speed, m/s. velocities: instance id -> float64[3] m/s of each moving thing, in
    the sensor frame of frame 0. ``frame(k)`` makes scan k.
    """

    spec: SensorSpec
    seed: int
    scene: Scene
    center: np.ndarray
    yaw: np.ndarray
    row_velocity: np.ndarray
    ego_xy_yaw: np.ndarray  # float64[F, 3] scene frame
    ego_sv: np.ndarray  # float64[F, 2] street frame
    tilts: np.ndarray  # float64[F, 3, 3] world-from-sensor
    cal: LaserCalibration
    poses: np.ndarray
    times: np.ndarray
    speeds: np.ndarray
    velocities: dict[int, np.ndarray]
    turn: Turn | None = None

    @property
    def frames(self) -> int:
        return int(self.times.size)

    def scene_at(self, k: int) -> Scene:
        """The world at frame k in the ego's level frame (the sensor's frame before its tilt)."""
        x, y, yw = self.ego_xy_yaw[k]
        c = self.center + self.row_velocity * self.times[k]
        cs, sn = math.cos(yw), math.sin(yw)
        dx, dy = c[:, 0] - x, c[:, 1] - y
        center = np.stack([cs * dx + sn * dy, -sn * dx + cs * dy, c[:, 2]], axis=1)
        yaw = self.yaw - yw
        # The roof of the ego vehicle rides with it; the ground planes have no position.
        fixed = (self.scene.semantic == SEM_ABSORB) | (self.scene.kind == PLANE)
        center[fixed], yaw[fixed] = self.center[fixed], self.yaw[fixed]
        lay = self.scene.layout
        s_e, v_e = self.ego_sv[k]
        layout = replace(lay, heading=lay.heading - yw, s0=lay.s0 - s_e, s1=lay.s1 - s_e, v0=lay.v0 - v_e,
                         v1=lay.v1 - v_e) if isinstance(lay, GroundLayout) else None
        return replace(self.scene, center=center, yaw=yaw, layout=layout)

    def frame(self, k: int) -> SynthScan:
        """Scan k (points in its sensor frame, labels with the drive's instance ids)."""
        rng = np.random.default_rng([self.seed, k])
        dz = self.spec.height_m - SENSOR_HEIGHT
        caster, cal = make_caster(rng, self.tilts[k], self.spec, cal=self.cal, height_offset=dz)
        scene = self.scene_at(k)
        caster.add(scene, range(scene.n))
        tie = GroundTie(self.seed, *(float(v) for v in self.ego_xy_yaw[k]))
        return to_points(scene, caster, cal, rng, self.spec, height_offset=dz, renumber=False, tie=tie)


#: The stream of the drive's seed that draws its turn and the cross street it turns into (apart,
#: so that a drive that goes straight is the same as one drawn without turns).
_TURN_STREAM = 0x7475726E
#: The ego vehicle's footprint about its sensor (m): ahead, behind, half width, and the room it
#: keeps to anything in its way.
_EGO_BOX = (2.5, 2.1, 0.95, 0.5)


def _in_the_way(scene: Scene, center: np.ndarray, row_velocity: np.ndarray, ego: np.ndarray,
                times: np.ndarray) -> np.ndarray:
    """bool[P]: the rows of the things (whole instances) that stand or move into the ego's
    footprint at some frame. ego: float64[F, 3] scene-frame x, y (m), yaw (rad); times float64[F] s."""
    idx = np.nonzero(scene.instance > 0)[0]
    reach = np.hypot(scene.size[idx, 0], scene.size[idx, 1])
    ahead, behind, half_width, room = _EGO_BOX
    hit = np.zeros(idx.size, dtype=bool)
    for k in range(times.size):
        p = center[idx, :2] + row_velocity[idx, :2] * times[k] - ego[k, :2]
        c, s = math.cos(ego[k, 2]), math.sin(ego[k, 2])
        x, y = c * p[:, 0] + s * p[:, 1], -s * p[:, 0] + c * p[:, 1]
        hit |= (np.abs(x - (ahead - behind) / 2) < (ahead + behind) / 2 + room + reach) & (
            np.abs(y) < half_width + room + reach)
    return np.isin(scene.instance, np.unique(scene.instance[idx[hit]]))


def _drop_rows(scene: Scene, drop: np.ndarray) -> Scene:
    """The scene without the rows ``drop`` (bool[P])."""
    keep = ~drop
    return replace(scene, **{f: getattr(scene, f)[keep] for f in (
        "kind", "center", "size", "yaw", "porosity", "semantic", "instance", "reflectivity", "texture")})


def _into_turn(w: StreetWorld, rng: np.random.Generator, speeds: np.ndarray, plan: TurnPlan
               ) -> tuple[np.ndarray, float]:
    """The speeds (float64[F], m/s) of a turning drive and the main street's s (m) where it starts.

    It follows ``speeds`` but slows for the turn, stops before the junction as often as a drive
    that goes straight (``JUNCTION_STOP_SHARE``), and starts where it gets 5 m past the arc (at
    most 3 m before the arc; without its stop where that is not enough).
    """
    assert w.cross is not None
    turn = plan.turn
    sx, hw, sww = w.cross
    stop = rng.random() < JUNCTION_STOP_SHARE
    line = min(sx - hw - sww - 2.5 - uniform(rng, 0.5, 2.0), turn.a0 - 1.0)
    wait = round(uniform(rng, 2.0, 5.0) / FRAME_DT)
    for stops in ((True, False) if stop else (False,)):
        start = plan.start
        for _ in range(8):
            out = turn_speeds(speeds, turn, start, FRAME_DT)
            stopped = stop_before(out, line - start, wait) if stops and line - start > 3.0 else None
            if stopped is not None:
                out = turn_speeds(stopped, turn, start, FRAME_DT)
            short = turn.a1 + 5.0 - (start + float(np.sum(out[:-1])) * FRAME_DT)
            if short <= 0 or start >= turn.a0 - 3.0:
                break
            start = min(start + short, turn.a0 - 3.0)
        if short <= 0:
            break
    return out, start


def _turning(speeds: np.ndarray, plan: TurnPlan, a_start: float) -> _Path:
    """The path of a turning drive from s = a_start at ``speeds`` (see ``scan.synth.junction``)."""
    a = a_start + np.concatenate([[0.0], np.cumsum(speeds[:-1] * FRAME_DT)])
    s, v, psi = plan.turn.at(a)
    return _Path(s, v, psi, (0.0, 1.0, 0.0))


def compose_drive(seed: int, frames: int, spec: SensorSpec) -> DriveWorld:
    """A drive of ``frames`` scans at 10 Hz of sensor ``spec`` through one street, which may turn
    into its cross street (see the module)."""
    if int(frames) < 1:
        raise ValueError(f"frames must be >= 1, got {frames}")
    rng = np.random.default_rng(seed)
    speeds = ego_speeds(rng, int(frames))
    path = _ego_path(speeds, (uniform(rng, 0.0, 0.25), uniform(rng, 40.0, 120.0), uniform(rng, 0.0, 2 * math.pi)))
    s0, s1 = float(path.s[0]), float(path.s[-1])
    w = compose_street(rng, ego_path=(s0, s1))
    turn_rng = np.random.default_rng([int(seed), _TURN_STREAM])
    plan = plan_turn(w, turn_rng, s1 - s0)
    streets = [(w, 1)]
    if plan is None:
        _populate(w, s0, s1)
    else:
        speeds, s0 = _into_turn(w, turn_rng, speeds, plan)
        path = _turning(speeds, plan, s0)
        _populate(w, s0, plan.turn.a0)
        first = w.b.next_instance
        streets.append((compose_arm(w, turn_rng, plan, float(np.sum(speeds)) * FRAME_DT), first))
    scene = w.b.freeze(w.salt, w.layout())
    if scene.instance.max(initial=0) >= 1 << 16:
        raise ValueError(f"drive seed {seed}: {scene.instance.max()} instances do not fit the label's 16 bits")
    center, yaw, row_vel, vel = _motion(streets, scene, rng)
    if plan is None:
        speeds, path = _junction_stop(w, rng, speeds, path)
    xy = np.array([w.world(float(a), float(b)) for a, b in zip(path.s, path.v)])
    ego = np.c_[xy, w.heading + path.psi]
    t = np.arange(int(frames)) * FRAME_DT
    if plan is not None:  # nothing stands or drives where the turn goes
        drop = _in_the_way(scene, center, row_vel, ego, t)
        scene, center, yaw, row_vel = _drop_rows(scene, drop), center[~drop], yaw[~drop], row_vel[~drop]
        kept = set(np.unique(scene.instance).tolist())
        vel = {i: u for i, u in vel.items() if i in kept}
    pitch0, roll0 = draw_tilt(rng)
    ph = rng.uniform(0, 2 * math.pi, 2)
    # The body pitches and rolls slowly around the drive's tilt (road grade and cross-fall).
    tilts = np.stack([tilt(pitch0 + math.radians(0.3) * math.sin(2 * math.pi * tk / 4.0 + ph[0]),
                           roll0 + math.radians(0.2) * math.sin(2 * math.pi * tk / 3.0 + ph[1])) for tk in t])
    dz = spec.height_m - SENSOR_HEIGHT
    scene_from_sensor = np.stack([_pose(*ego[k], tilts[k], dz) for k in range(int(frames))])
    poses = np.linalg.inv(scene_from_sensor[0]) @ scene_from_sensor
    poses[0] = np.eye(4)
    r0 = scene_from_sensor[0, :3, :3].T
    return DriveWorld(spec=spec, seed=int(seed), scene=scene, center=center, yaw=yaw, row_velocity=row_vel,
                      ego_xy_yaw=ego, ego_sv=np.c_[path.s, path.v], tilts=tilts, cal=draw_calibration(rng, spec),
                      poses=poses, times=t, speeds=speeds, velocities={i: r0 @ v for i, v in vel.items()},
                      turn=None if plan is None else plan.turn)
