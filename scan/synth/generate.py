"""One scan: compose a street, cast it, make every class it holds visible, turn the hits into points."""

from __future__ import annotations

import logging
import math

import numpy as np

from scan.synth.objects import THING_MODELS, SceneBuilder, box_part, Model, sign_model, tree_model
from scan.synth.raycast import RangeImageCaster
from scan.synth.scene import (
    BICYCLE, BUILDING, CLASS_RAW_IDS, FENCE, MAX_RANGE, MOTORCYCLE, OTHER_GROUND, PARKING, PERSON,
    PLANE, POLE, ROAD, Scene, SEM_GROUND, SENSOR_HEIGHT, SIDEWALK, SynthScan, TERRAIN, TRAFFIC_SIGN, TRUNK,
    VEGETATION, uniform,
)
from scan.synth.sensor import make_caster, to_points
from scan.synth.sensors import DEFAULT_SENSOR, SensorSpec, get_sensor
from scan.synth.street import compose_street, sidewalk_spot, StreetWorld

logger = logging.getLogger(__name__)

_MIN_RAYS = 25


def _try_fallback(w: StreetWorld, caster: RangeImageCaster, cls: int) -> bool:
    """Add one visible object of class ``cls`` near the sensor; False if no spot works."""
    rng = w.rng
    for attempt in range(60):
        s = float(rng.choice([-1, 1])) * uniform(rng, 4.0, 15.0 + attempt)
        sd = w.sides[int(rng.integers(0, 2))]
        road_spot = uniform(rng, w.road[0] + 0.6, w.road[1] - 0.6)
        if cls in THING_MODELS:
            m = THING_MODELS[cls](rng)
            if cls in (PERSON, BICYCLE, MOTORCYCLE) and attempt < 25:
                v = sidewalk_spot(w, sd) if cls == PERSON else sd.out(sd.curb_v, 0.6)
            else:
                v = road_spot
            yaw = uniform(rng, -math.pi, math.pi) if cls == PERSON else float(rng.choice([0.0, math.pi]))
        elif cls in (POLE, TRAFFIC_SIGN):
            m, v, yaw = sign_model(rng), sd.out(sd.curb_v, 0.3), uniform(rng, -3, 3)
        elif cls in (TRUNK, VEGETATION):
            m, v, yaw = tree_model(rng, big=cls == VEGETATION), sd.out(sd.curb_v, 0.8), 0.0
        elif cls == FENCE:
            L = uniform(rng, 3, 8)
            m = Model((box_part(0, 0, 0.0, uniform(rng, 0.9, 1.6), L / 2, 0.04, FENCE, uniform(rng, 0.15, 0.45),
                                0.05),), L / 2, 0.04, False)
            v, yaw = sd.out(sd.front, 0.3), 0.0
        elif cls == BUILDING:
            L = uniform(rng, 6, 15)
            m = Model((box_part(0, 0, -0.2, uniform(rng, 4, 10), L / 2, 4.0, BUILDING, uniform(rng, 0.15, 0.5),
                                0.05),), L / 2, 4.0, False)
            v, yaw = sd.out(sd.front, 4.5), 0.0
        else:
            return False
        got = w.occ._cells(s, v, yaw, m.half_length + 0.1, m.half_width + 0.1)
        if got is None or np.any(w.occ.grid[got[0]] & got[1]):
            continue
        n0 = len(w.b.rows)
        probe = SceneBuilder()
        probe.rows = list(w.b.rows)
        probe.next_instance = w.b.next_instance
        x, y = w.world(s, v)
        probe.add_model(m, x, y, w.support(s, v), w.heading + yaw)
        scene = probe.freeze(w.salt, None)
        new = range(n0, scene.n)
        if caster.visible(scene, new) >= _MIN_RAYS:
            w.occ.place(s, v, yaw, m.half_length, m.half_width, 0.1, force=True)
            w.b.rows = probe.rows
            w.b.next_instance = probe.next_instance
            caster.add(scene, new)
            return True
    return False


def _ground_patch(w: StreetWorld, caster: RangeImageCaster, scene: Scene, cls: int) -> bool:
    """Paint a patch of ground class ``cls`` over visible terrain (or other ground) near the sensor."""
    rng = w.rng
    plane = np.nonzero(scene.kind == PLANE)[0]
    hit = np.isin(caster.ids, plane) & (caster.ranges < 35)
    if not hit.any():
        return False
    pts = caster.hit_points(hit)
    lay = w.layout()
    sem, _ = lay.classify(pts[:, 0], pts[:, 1])
    for canvas in (TERRAIN, OTHER_GROUND, PARKING, ROAD):
        if canvas == cls:
            continue
        idx = np.nonzero(sem == canvas)[0]
        if idx.size < _MIN_RAYS:
            continue
        for _ in range(10):
            i = int(idx[rng.integers(0, idx.size)])
            c, s_ = math.cos(w.heading), math.sin(w.heading)
            ss = c * pts[i, 0] + s_ * pts[i, 1]
            vv = -s_ * pts[i, 0] + c * pts[i, 1]
            hs, hv = uniform(rng, 2, 5), uniform(rng, 1.5, 3)
            ps = c * pts[:, 0] + s_ * pts[:, 1]
            pv = -s_ * pts[:, 0] + c * pts[:, 1]
            inside = (np.abs(ps - ss) <= hs) & (np.abs(pv - vv) <= hv) & (sem == canvas)
            if inside.sum() >= _MIN_RAYS:
                w.rect(ss - hs, ss + hs, vv - hv, vv + hv, cls, uniform(rng, 0.35, 0.55), canvas)
                return True
    return False


# ------------------------------------------------------------------------------------ the scan


def compose_scene(seed: int) -> Scene:
    """The street scene of ``generate_scan(seed)``, before the objects that scan may add to make
    every class its street holds visible (those depend on the ray casting). Ground-plane points are
    labelled by ``scene.layout``."""
    w = compose_street(np.random.default_rng(seed))
    return w.b.freeze(w.salt, w.layout())


def tilt(pitch: float, roll: float) -> np.ndarray:
    """float64[3, 3] world-from-sensor rotation of a sensor pitched and rolled (radians)."""
    cp, sp, cr, sr = math.cos(pitch), math.sin(pitch), math.cos(roll), math.sin(roll)
    return np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]]) @ np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])


def draw_tilt(rng: np.random.Generator) -> tuple[float, float]:
    """(pitch, roll) radians: the vehicle pitches and rolls, and real streets slope (grades of a
    few per cent, cross-fall), so the sensor is tilted against the scene."""
    pitch = float(np.clip(rng.normal(0.0, math.radians(1.0)), -math.radians(3.0), math.radians(3.0)))
    roll = float(np.clip(rng.normal(0.0, math.radians(0.8)), -math.radians(2.5), math.radians(2.5)))
    return pitch, roll


def generate_scan(seed: int, sensor: str | SensorSpec = DEFAULT_SENSOR) -> SynthScan:
    """A labelled synthetic scan of ``sensor`` (a ``sensors.SENSORS`` name or spec); the same seed
    gives the same scan, bit for bit.

    Returns ``SynthScan`` with points float32[N, 4] (x, y, z metres in the sensor frame, the
    sensor ``spec.height_m`` above the road; intensity in the sensor's unit, for the HDL-64E KITTI
    reflectance in [0, 1]) and labels uint32[N]; N is 100k-130k for the HDL-64E. Every stuff class
    and the car have rays, and so does each rare thing class the street holds
    (``street.RARE_THING_RATES``).
    """
    spec = sensor if isinstance(sensor, SensorSpec) else get_sensor(sensor)
    rng = np.random.default_rng(seed)
    w = compose_street(rng)
    world_from_sensor = tilt(*draw_tilt(rng))
    dz = spec.height_m - SENSOR_HEIGHT
    caster, cal = make_caster(rng, world_from_sensor, spec, height_offset=dz)
    scene = w.b.freeze(w.salt, None)
    caster.add(scene, range(scene.n))

    # Guarantee every class the street holds (checked on rays, before dropout).
    for _ in range(3):
        scene = w.b.freeze(w.salt, w.layout())
        counts = _class_ray_counts(caster, scene)
        missing = [c for c in CLASS_RAW_IDS if counts.get(c, 0) < _MIN_RAYS and c not in w.absent]
        if not missing:
            break
        for cls in missing:
            if cls in (PARKING, OTHER_GROUND, TERRAIN, ROAD):
                ok = _ground_patch(w, caster, scene, cls)
            elif cls == SIDEWALK:
                ok = False
            else:
                ok = _try_fallback(w, caster, cls)
            if not ok:
                logger.debug("seed %d: could not make class %d visible", seed, cls)
    scene = w.b.freeze(w.salt, w.layout())
    return to_points(scene, caster, cal, rng, spec, height_offset=dz)


def _class_ray_counts(caster: RangeImageCaster, scene: Scene) -> dict[int, int]:
    hit = (caster.ids >= 0) & (caster.ranges <= MAX_RANGE)
    ids = caster.ids[hit]
    sem = scene.semantic[ids].copy()
    g = sem == SEM_GROUND
    if g.any() and scene.layout is not None:
        pts = caster.hit_points(hit)[g]
        sem[g], _ = scene.layout.classify(pts[:, 0], pts[:, 1])
    u, c = np.unique(sem, return_counts=True)
    return {int(a): int(b) for a, b in zip(u, c)}

