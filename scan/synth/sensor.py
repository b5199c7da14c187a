"""The simulated HDL-64E: laser calibration, blind zone, rough ground, noise, dropout and reflectance.

What makes a scan look like a real SemanticKITTI scan rather than an ideal one (each measured
against real scans, see ``docs/synthetic-data.md``):

* **Per-laser calibration.** The 64 lasers sit in two blocks (32 upper at ~1/3 degree, 32 lower at
  ~1/2 degree). Each laser has its own elevation error, azimuth phase, height above the sensor
  origin (upper block ~0.2 m, lower ~0.15 m, as HDL-64E calibration files give) and intensity gain:
  seen from the origin, a laser's elevation then varies with range, as in real scans.
* **Blind zone.** The car body hides everything within ~2.5 m of the sensor.
* **Rough ground.** Pavement has millimetre texture and centimetre micro-relief; terrain, from
  mown lawns to rough grass, undulates and is banked.
* **Reflectance.** Intensity = material reflectivity (a per-point spread per class: log-normal,
  linear on the ground, whose real intensities have no bright tail, plus dark road patches) x
  incidence term (``cos^k``, k per material: glossy paint and metal fall off fast, rough ground
  hardly) x range fall-off (flat near the car) x laser gain, plus noise, quantised to 0.01 as the
  KITTI files are: dark or glossy surfaces return exactly 0, retro-reflectors (sign faces, plates,
  markings) saturate.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from scan.synth.raycast import RangeImageCaster, surface_normals
from scan.synth.sensors import DEFAULT_SENSOR, SENSORS, SensorSpec
from scan.synth.scene import (
    BICYCLE, BUILDING, CAR, FENCE, MAX_RANGE, MIN_RANGE, MOTORCYCLE, OTHER_GROUND, OTHER_VEHICLE, OUTLIER,
    PARKING, PERSON, PLANE, POLE, ROAD, SEM_ABSORB, SEM_GROUND, SIDEWALK, TERRAIN, TRAFFIC_SIGN, TRUCK,
    TRUNK, VEGETATION, BICYCLIST, MOTORCYCLIST, Scene, SynthScan, uniform,
)

N_AZIMUTH = 2048
RANGE_NOISE_STD = 0.02
#: Range (m, σ) of the per-point height roughness of terrain, on top of its undulation; each scan
#: draws one value for its natural ground and one for its lawns, log-uniformly. Real terrain goes
#: from mown lawns (the SemanticKITTI sample's: its points spread 1.2-1.3 cm within 0.5 m cells, as
#: little as its road's near the car) to rough grass and soil (ten KITTI-360 scans: 2.8-3.7 cm). A
#: single roughness (1.5 cm) teaches a model that terrain is rougher than pavement, and one trained
#: so calls the sample's smooth lawn sidewalk; with 2 cm of noise added to the
#: lawn's heights the same model got 77 % of it right instead of 29 %.
TERRAIN_ROUGHNESS = (0.005, 0.035)


def terrain_roughness(rng: np.random.Generator) -> float:
    """One surface's per-point height roughness (m, σ), log-uniform over ``TERRAIN_ROUGHNESS``."""
    lo, hi = TERRAIN_ROUGHNESS
    return float(math.exp(uniform(rng, math.log(lo), math.log(hi))))


#: Nominal elevation of the 64 beams, degrees, top first: an upper block of 32 lasers at ~1/3
#: degree and a lower block of 32 at ~1/2 degree, like the HDL-64E (``sensors.SENSORS``).
HDL64_ELEVATIONS_DEG: np.ndarray = SENSORS[DEFAULT_SENSOR].elevations_deg
HDL64_ELEVATIONS_DEG.setflags(write=False)
#: Reported intensities are multiples of this (the KITTI files hold 0.00, 0.01, ..., 0.99).
INTENSITY_STEP = 0.01

#: Per class: (spread of the per-point reflectivity, incidence exponent k). The spread is
#: log-normal, except for the ``_LINEAR_SPREAD`` classes.
# The ground classes' k is near 0: rough pavement and grass scatter back at grazing incidence, and
# real HDL-64E intensities of road, sidewalk and terrain are the same at 4-10 m and 10-20 m
# (incidence 70-85 degrees), where even cos^0.25 takes a quarter off.
MATERIALS: dict[int, tuple[float, float]] = {
    ROAD: (0.35, 0.05), PARKING: (0.25, 0.05), SIDEWALK: (0.1, 0.05), OTHER_GROUND: (0.2, 0.05),
    TERRAIN: (0.22, 0.05), VEGETATION: (0.5, 0.2), TRUNK: (0.35, 0.4), BUILDING: (0.45, 0.5),
    FENCE: (0.5, 0.6), POLE: (0.6, 1.5), TRAFFIC_SIGN: (0.5, 0.8), CAR: (0.6, 1.5),
    TRUCK: (0.5, 1.2), OTHER_VEHICLE: (0.5, 1.2), BICYCLE: (0.6, 1.0), MOTORCYCLE: (0.6, 1.5),
    PERSON: (0.4, 0.5), BICYCLIST: (0.45, 0.6), MOTORCYCLIST: (0.45, 0.8),
}
DEFAULT_MATERIAL = (0.4, 0.5)
#: Ground classes whose per-point spread is linear, ``refl * (1 + spread * N)``. Real ground
#: intensities are a tight hump with a dark tail and hardly any bright points: at 3-15 m the two
#: real sets give, per scan, a road median of 0.23-0.27 with an interquartile range of 0.12 and
#: 0.1-0.3 % of points above 0.5, sidewalks 0.31-0.32 with 0.06-0.07, terrain 0.35-0.36 with
#: 0.09-0.11. A log-normal road spread puts a bright tail above and the bulk below the real road,
#: next to the synthetic sidewalk. The laser gains add the rest of the spread.
_LINEAR_SPREAD = frozenset({ROAD, PARKING, SIDEWALK, OTHER_GROUND, TERRAIN})
#: Share of road points that hit a dark patch (tar seams, repairs, wet or oily asphalt) at this
#: fraction of the street's reflectivity: most of them fall under the reporting threshold. The real
#: roads have 7-9 % of exact zeros at 3-15 m, sidewalks 2 %.
DARK_ROAD_SHARE, DARK_ROAD_FACTOR = 0.08, 0.12
#: Reflectivity from which a surface is a retro-reflector: no incidence fall-off.
RETRO_REFLECTIVITY = 0.75


@dataclass(frozen=True)
class LaserCalibration:
    """One sensor's lasers, top first (H beams, W columns a revolution).

    elevation_deg: float64[H] degrees, strictly descending. phase: float64[H] radians in
    [0, 2 pi / W), the azimuth of each laser's first column past the scan start. z_offset:
    float64[H] metres, the laser's height above the sensor origin. gain: float64[H] intensity factor.
    """

    elevation_deg: np.ndarray
    phase: np.ndarray
    z_offset: np.ndarray
    gain: np.ndarray


def draw_calibration(rng: np.random.Generator, spec: SensorSpec | None = None) -> LaserCalibration:
    """A plausible calibration of ``spec`` (default the HDL-64E): per-laser errors around its table."""
    if spec is not None and spec.name != DEFAULT_SENSOR:
        return _draw_generic_calibration(rng, spec)
    h = HDL64_ELEVATIONS_DEG.size
    upper = np.arange(h) < 32
    # Errors stay below half the smallest spacing (1/3 degree), so the order of the beams holds.
    el = HDL64_ELEVATIONS_DEG + np.clip(rng.normal(0.0, 0.06, h), -0.15, 0.15)
    z = np.where(upper, rng.uniform(0.17, 0.23, h), rng.uniform(0.12, 0.17, h))
    gain = np.exp(rng.normal(0.0, 0.12, h))
    phase = rng.uniform(0.0, 2 * math.pi / N_AZIMUTH, h) * (1 - 1e-9)
    return LaserCalibration(el, phase, z, gain)


def _draw_generic_calibration(rng: np.random.Generator, spec: SensorSpec) -> LaserCalibration:
    """Per-laser elevation errors (``spec.elevation_error_deg``, clipped to a third of the smallest
    beam gap so the order holds) and gains; every beam fires from the optical centre."""
    h = spec.beams
    lim = spec.min_spacing_deg / 3
    el = spec.elevations_deg + np.clip(rng.normal(0.0, spec.elevation_error_deg, h), -lim, lim)
    gain = np.exp(rng.normal(0.0, 0.12, h))
    phase = rng.uniform(0.0, 2 * math.pi / spec.columns, h) * (1 - 1e-9)
    return LaserCalibration(el, phase, np.zeros(h), gain)


def make_caster(rng: np.random.Generator, world_from_sensor: np.ndarray, spec: SensorSpec | None = None,
                cal: LaserCalibration | None = None, height_offset: float = 0.0
                ) -> tuple[RangeImageCaster, LaserCalibration]:
    """The range-image caster of a sensor (``spec``, default the HDL-64E), tilted by
    ``world_from_sensor`` and raised ``height_offset`` metres along its own z (a mounting height
    other than the scene's 1.73 m); ``cal`` reuses a calibration, else one is drawn."""
    width = N_AZIMUTH if spec is None else spec.columns
    if cal is None:
        cal = draw_calibration(rng, spec)
    az0 = float(rng.uniform(-math.pi, -math.pi + 2 * math.pi / width))
    z = cal.z_offset if height_offset == 0.0 else cal.z_offset + height_offset
    caster = RangeImageCaster(cal.elevation_deg, az0, width, world_from_sensor, z_offsets=z, phases=cal.phase)
    return caster, cal


def _undulation(rng: np.random.Generator, x: np.ndarray, y: np.ndarray, amplitude: float,
                wavelength: tuple[float, float] = (15.0, 60.0), waves: int = 4) -> np.ndarray:
    """A smooth random height field (metres) at x, y (metres), zero at the sensor, |h| <~ amplitude."""
    h = np.zeros_like(x)
    for _ in range(waves):
        k = 2 * math.pi / uniform(rng, *wavelength)
        a = uniform(rng, 0, 2 * math.pi)
        ph = uniform(rng, 0, 2 * math.pi)
        h += (np.sin(k * (math.cos(a) * x + math.sin(a) * y) + ph) - math.sin(ph)) * (amplitude / waves)
    return h


def ground_relief(rng: np.random.Generator, x: np.ndarray, y: np.ndarray, sem: np.ndarray,
                  noise_rng: np.random.Generator | None = None) -> np.ndarray:
    """Height (metres) of the ground surface above the ideal plane at x, y (float64[M]) of class sem.

    Long undulations (a few cm over 15-60 m), micro-relief (2-4 cm over 3-10 m: patches, ruts,
    settlement; a plane fitted to the road at 5-15 m leaves 2-4.5 cm, real 4.6-5.0 cm), terrain's
    own undulation, and per-point roughness: a few millimetres on pavement (its texture depth is
    0.5-3 mm), 0.5-3.5 cm on terrain (mown lawns to rough grass and soil, ``TERRAIN_ROUGHNESS``).
    At fine scale real ground is smooth: within 0.5 m cells real road and sidewalk points spread
    0.4-1.1 cm in z, terrain 1.2-3.7 cm (the real sample and ten KITTI-360 scans); centimetres of
    per-point noise on pavement teach a model that smooth ground is something else
    (``docs/synthetic-data.md``). ``noise_rng`` draws the per-point roughness (default ``rng``,
    which then draws everything): a drive keeps ``rng`` the same in every frame, so that the
    relief stays where it is in the world.
    """
    dz = _undulation(rng, x, y, uniform(rng, 0.01, 0.06))
    dz += _undulation(rng, x, y, uniform(rng, 0.08, 0.15), wavelength=(3.0, 10.0), waves=6)
    terrain = np.where(sem == TERRAIN, 1.0, 0.0)
    dz += terrain * _undulation(rng, x, y, uniform(rng, 0.1, 0.45), wavelength=(3.0, 15.0))
    noise = rng if noise_rng is None else noise_rng
    dz += noise.normal(0.0, 1.0, x.shape) * np.where(sem == TERRAIN, terrain_roughness(rng), uniform(rng, 0.002, 0.005))
    return dz


def range_falloff(t: np.ndarray) -> np.ndarray:
    """Intensity factor float64[M] at range t (float64[M], m): 1 up to 12 m, then falling, to 0.71
    at 28 m and 0.30 at 50 m.

    Real HDL-64E scans (the SemanticKITTI sample and ten KITTI-360 scans) keep every class's mean
    intensity flat from 4 to 20 m and lose 25-30 % of it by 20-40 m: the sensor's gain control
    compensates range near the car (``docs/synthetic-data.md`` has the tables).
    """
    return 1.0 / (1.0 + (np.maximum(t - 12.0, 0.0) / 25.0) ** 2)


def reflectance(rng: np.random.Generator, sem: np.ndarray, refl: np.ndarray, cos_inc: np.ndarray,
                t: np.ndarray, gain: np.ndarray, porous: np.ndarray) -> np.ndarray:
    """Reported intensity float64[M] in [0, 1], multiples of ``INTENSITY_STEP``.

    sem: int64[M] raw class; refl: float64[M] mean reflectivity of the surface hit; cos_inc:
    float64[M] cosine of the incidence angle; t: float64[M] range (m); gain: float64[M] the laser's
    gain; porous: bool[M] hits on a porous surface (leaves, mesh: part of the beam only).
    """
    spread = np.full(sem.shape, DEFAULT_MATERIAL[0])
    k = np.full(sem.shape, DEFAULT_MATERIAL[1])
    linear = np.zeros(sem.shape, dtype=bool)
    for c, (sd, kk) in MATERIALS.items():
        m = sem == c
        spread[m], k[m] = sd, kk
        linear[m] = c in _LINEAR_SPREAD
    noise = rng.normal(0.0, 1.0, sem.shape)
    rho = refl * np.where(linear, np.maximum(1.0 + spread * noise, 0.05), np.exp(noise * spread - spread**2 / 2))
    dark = (sem == ROAD) & (rng.random(sem.shape) < DARK_ROAD_SHARE)
    rho[dark] *= DARK_ROAD_FACTOR
    retro = refl >= RETRO_REFLECTIVITY
    inc = np.where(retro, 1.0, np.clip(cos_inc, 1e-3, 1.0) ** k)
    # A retro-reflector's return is orders of magnitude above a diffuse one's and saturates the
    # detector far out; it keeps a gentle fall-off.
    fall = np.where(retro, 1.0 / (1.0 + (t / 60.0) ** 2), range_falloff(t))
    partial = np.where(porous, rng.uniform(0.3, 1.0, sem.shape), 1.0)
    i = rho * inc * fall * partial * gain * np.where(retro, 1.6, 1.0)
    # Weak returns often fall under the detector's reporting threshold: reported as 0.
    i = np.where(rng.random(sem.shape) < np.exp(-np.maximum(i, 0.0) / 0.045), 0.0, i)
    i = i + rng.normal(0.0, 0.01, sem.shape) * (i > 0)
    return np.clip(np.round(i / INTENSITY_STEP) * INTENSITY_STEP, 0.0, 0.99)


def blind_radius(rng: np.random.Generator, azimuth: np.ndarray) -> np.ndarray:
    """Horizontal range (m) below which the car body hides returns, per azimuth (radians, x forward).

    The sensor sits above the middle of the car: the hidden zone is longer ahead and behind.
    """
    front, side = uniform(rng, 2.6, 3.4), uniform(rng, 2.2, 2.8)
    c, s = np.cos(azimuth), np.sin(azimuth)
    return 1.0 / np.sqrt((c / front) ** 2 + (s / side) ** 2)


def _returning_pixels(scene: Scene, caster: RangeImageCaster, rng: np.random.Generator
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Rows and columns (int64[M] each) of the range-image pixels that return a point.

    A pixel returns when it hit a non-absorbing surface within the sensor's range, its column's
    packet was not lost (0-40 of 2048 columns dropped, as many in proportion for other widths) and
    it survives a 3-8 % random dropout (less when that would leave fewer than ~101,000 points of
    64 x 2048 rays, as real HDL-64E scans hold; in proportion for other sensors).
    """
    height, width = caster.ranges.shape
    ids_all = caster.ids
    keep = (ids_all >= 0) & (caster.ranges <= MAX_RANGE) & (caster.ranges >= MIN_RANGE)
    keep &= scene.semantic[np.maximum(ids_all, 0)] != SEM_ABSORB
    lost = int(rng.integers(0, 1 + round(40 * width / N_AZIMUTH)))
    keep[:, rng.choice(width, size=lost, replace=False)] = False  # lost packets
    n_hit = int(keep.sum())
    p_drop = float(rng.uniform(0.03, 0.08))
    floor = 101_000 if height * width == 64 * N_AZIMUTH else 101_000 * height * width / (64 * N_AZIMUTH)
    if n_hit * (1 - p_drop) < floor:
        p_drop = max(0.0, 1.0 - floor / max(n_hit, 1))
    keep &= rng.random((height, width)) >= p_drop
    return np.nonzero(keep)


@dataclass(frozen=True)
class GroundTie:
    """Ties the ground's relief to the world on a drive: the level frame of the scan sits at
    (x, y) metres, turned by yaw radians, in the world, and ``seed`` draws the relief's shape."""

    seed: int
    x: float
    y: float
    yaw: float

    def rng(self) -> np.random.Generator:
        """The same generator in every frame of the drive."""
        return np.random.default_rng([self.seed, 0x67726F756E64])

    def world(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World x, y (float64[M] each) of level-frame x, y."""
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        return self.x + c * x - s * y, self.y + s * x + c * y


def _rough_ranges(rng: np.random.Generator, scene: Scene, ids: np.ndarray, hitp: np.ndarray, t: np.ndarray,
                  d: np.ndarray, normals: np.ndarray, sem: np.ndarray, ground: np.ndarray,
                  porous: np.ndarray, tie: GroundTie | None = None) -> np.ndarray:
    """The ranges t (float64[M], m) of the rays d (float64[M, 3]) moved by ground roughness and noise.

    The ground is not a perfect plane: ground-plane returns move along their ray onto a rough
    surface, level under the sensor; raised slabs (sidewalks, lawns) get their own roughness.
    Then range noise; leaves let the beam in a little before it returns. ``t`` is updated in place
    before the noise is added; the result is a new array. With ``tie`` the relief's shape is the
    world's (the same in every frame of a drive); its per-point roughness is still drawn per scan.
    """
    gp = ground & (scene.kind[ids] == PLANE)
    shape = rng if tie is None else tie.rng()
    gx, gy = (hitp[:, 0], hitp[:, 1]) if tie is None else tie.world(hitp[:, 0], hitp[:, 1])
    dz = ground_relief(shape, gx[gp], gy[gp], sem[gp], noise_rng=None if tie is None else rng)
    t[gp] = t[gp] + np.clip(dz / np.minimum(d[gp, 2], -0.02), -3.0, 3.0)
    slab = ~gp & np.isin(sem, (SIDEWALK, TERRAIN, OTHER_GROUND)) & (np.abs(normals[:, 2]) > 0.9)
    lawn = sem[slab] == TERRAIN
    dz_slab = rng.normal(0.0, 1.0, int(slab.sum())) * np.where(lawn, terrain_roughness(shape), 0.004)
    # Lawns are not level either: their own undulation, a little flatter than the natural ground's.
    dz_slab += lawn * _undulation(shape, gx[slab], gy[slab], uniform(shape, 0.05, 0.25), wavelength=(3.0, 15.0))
    t[slab] = t[slab] + np.clip(dz_slab / np.minimum(d[slab, 2], -0.02), -1.5, 1.5)
    t = t + rng.normal(0.0, RANGE_NOISE_STD, t.shape)
    leafy = (sem == VEGETATION) & porous
    t[leafy] += np.minimum(rng.exponential(0.12, int(leafy.sum())), 0.5)
    return t


def _add_outliers(rng: np.random.Generator, xyz: np.ndarray, origins: np.ndarray, d: np.ndarray, t: np.ndarray,
                  sem: np.ndarray, inst: np.ndarray, intensity: np.ndarray) -> None:
    """Turn some points into outliers, in place: multipath returns that appear below the road
    (~20) and a few dust returns (~8) before their surface; labelled ``OUTLIER``, instance 0."""
    road_idx = np.nonzero(sem == ROAD)[0]
    k1 = min(int(rng.poisson(20)), road_idx.size)
    mp = rng.choice(road_idx, size=k1, replace=False) if k1 else np.zeros(0, dtype=np.int64)
    xyz[mp] = origins[mp] + d[mp] * np.minimum(t[mp] + rng.uniform(3.0, 25.0, k1), MAX_RANGE)[:, None]
    k2 = int(rng.poisson(8))
    du = rng.choice(t.size, size=min(k2, t.size), replace=False)
    xyz[du] = origins[du] + d[du] * (rng.uniform(0.3, 0.9, du.size) * t[du])[:, None]
    sem[mp], sem[du], inst[mp], inst[du] = OUTLIER, OUTLIER, 0, 0
    intensity[mp] = np.round(intensity[mp] * 0.3, 2)
    intensity[du] = np.round(rng.uniform(0.0, 0.1, du.size), 2)


def _renumber_instances(inst: np.ndarray) -> None:
    """Renumber the instance ids > 0 of int64[M] ``inst`` 1..K in order of first appearance, in place."""
    thing = inst > 0
    if thing.any():
        uniq, first = np.unique(inst[thing], return_index=True)
        order = np.argsort(first)
        new = np.empty(uniq.size, dtype=np.int64)
        new[order] = np.arange(1, uniq.size + 1)
        inst[thing] = new[np.searchsorted(uniq, inst[thing])]


def to_points(scene: Scene, caster: RangeImageCaster, cal: LaserCalibration, rng: np.random.Generator,
              spec: SensorSpec | None = None, height_offset: float = 0.0, renumber: bool = True,
              tie: GroundTie | None = None) -> SynthScan:
    """Turn the depth buffer into noisy, labelled points (dropout, noise, intensity, outliers).

    ``spec`` gives the intensity unit (default KITTI reflectance); ``height_offset`` is the one the
    caster was made with (points are reported from the sensor origin); ``renumber`` numbers the
    instances 1..K in order of appearance (a single scan), else the scene's ids are kept (a drive);
    ``tie`` keeps the ground's relief where it is in the world (a drive).
    """
    rows, cols = _returning_pixels(scene, caster, rng)
    ids = caster.ids[rows, cols]
    t = caster.ranges[rows, cols]
    d = caster.wdirs[rows, cols]  # scene frame, for the physics; points are made in the sensor frame
    o = caster.origins[rows]
    hitp = o + d * t[:, None]

    sem = scene.semantic[ids].copy()
    refl = scene.reflectivity[ids].copy()
    ground = sem == SEM_GROUND
    if scene.layout is not None and ground.any():
        sem[ground], refl[ground] = scene.layout.classify(hitp[ground, 0], hitp[ground, 1])
    else:
        sem[ground] = ROAD
    inst = scene.instance[ids].copy()

    normals = surface_normals(scene, ids, hitp)
    cos_inc = np.abs(np.sum(normals * d, axis=1))
    porous = scene.porosity[ids] > 0
    intensity = reflectance(rng, sem, refl, cos_inc, t, cal.gain[rows], porous)
    t = _rough_ranges(rng, scene, ids, hitp, t, d, normals, sem, ground, porous, tie)

    # What the adjustments pushed past the sensor's range gives no return.
    ok = (t <= MAX_RANGE) & (t >= MIN_RANGE)
    d, o, t, sem, inst, intensity = d[ok], o[ok], t[ok], sem[ok], inst[ok], intensity[ok]
    xyz = o + d * t[:, None]
    sensor_xyz = xyz @ caster.rot  # scene frame -> sensor frame (row vectors: x @ R = R^T x)
    az = np.arctan2(sensor_xyz[:, 1], sensor_xyz[:, 0])
    seen = np.hypot(sensor_xyz[:, 0], sensor_xyz[:, 1]) >= blind_radius(rng, az)
    d, o, t, sem, inst, intensity, xyz = d[seen], o[seen], t[seen], sem[seen], inst[seen], intensity[seen], xyz[seen]
    _add_outliers(rng, xyz, o, d, t, sem, inst, intensity)
    if renumber:
        _renumber_instances(inst)

    points = np.empty((t.size, 4), dtype=np.float32)
    sensor_xyz = xyz @ caster.rot
    if height_offset != 0.0:
        sensor_xyz[:, 2] -= height_offset
    points[:, :3] = sensor_xyz
    points[:, 3] = intensity if spec is None else spec.report_intensity(intensity)
    labels = (sem.astype(np.uint32) & np.uint32(0xFFFF)) | (inst.astype(np.uint32) << np.uint32(16))
    return SynthScan(points=points, labels=labels)
