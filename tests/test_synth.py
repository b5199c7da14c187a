"""Tests of the synthetic LiDAR world (scan.synth) and of ``scan-synth``.

Scans cost ~0.3 s each: the module generates a short sequence of three once (module fixture) and
reuses it; the CLI test writes one of them again plus one more.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest
from click.testing import CliRunner

from scan import synth
from scan.runtime.labels import map_raw_to_learning
from scan.synth import (
    BOX,
    CLASS_RAW_IDS,
    CYLINDER,
    ELLIPSOID,
    HDL64_ELEVATIONS_DEG,
    MAX_RANGE,
    PLANE,
    THING_RAW_IDS,
    RangeImageCaster,
    Scene,
    cast_rays,
    compose_scene,
    frame_seed,
    generate_scan,
    surface_normals,
)
from scan.synth.objects import RETRO_SIGN_SHARE, STREET_TREE_CLEARANCE, STREET_TREE_RADIUS
from scan.synth.sensor import (
    MATERIALS, DARK_ROAD_FACTOR, DARK_ROAD_SHARE, RETRO_REFLECTIVITY, TERRAIN_ROUGHNESS, reflectance,
    terrain_roughness,
)
from scan.synth.street import (JUNCTION_AT_CAR_SHARE, JUNCTION_SHARE, PARKING_LANE_SHARE, PARKING_SIDE_SHARE,
                               RARE_THING_RATES, ROAD_REFLECTIVITY, SIDEWALK_REFLECTIVITY, SIDEWALK_WIDTH,
                               compose_street)
from scan.synth_cli import main

BASE_SEED = 7
SEQUENCE = "00"
FRAMES = 3


@pytest.fixture(scope="module")
def sequence() -> list[synth.SynthScan]:
    """Frames 0..2 of sequence 00 under base seed 7, as ``scan-synth`` would make them."""
    return [generate_scan(frame_seed(BASE_SEED, SEQUENCE, f)) for f in range(FRAMES)]


@pytest.fixture(scope="module")
def streets() -> list[synth.SynthScan]:
    """Twelve frames of sequence 01 under base seed 7: enough streets for the properties that rare
    things, drawn per street (version 5 on), make a matter of chance in three."""
    return [generate_scan(frame_seed(BASE_SEED, "01", f)) for f in range(12)]


def _street(sequence: str, frame: int):
    """The street ``scan-synth`` composes for ``frame`` of ``sequence`` under the base seed."""
    return compose_street(np.random.default_rng(frame_seed(BASE_SEED, sequence, frame)))


def _split(scan: synth.SynthScan) -> tuple[np.ndarray, np.ndarray]:
    return (scan.labels & 0xFFFF).astype(np.int64), (scan.labels >> 16).astype(np.int64)


def _scene(*prims: tuple) -> Scene:
    """A scene from (kind, center, size, yaw, porosity, semantic) tuples."""
    n = len(prims)
    return Scene(
        kind=np.array([p[0] for p in prims], dtype=np.int8),
        center=np.array([p[1] for p in prims], dtype=np.float64).reshape(n, 3),
        size=np.array([p[2] for p in prims], dtype=np.float64).reshape(n, 3),
        yaw=np.array([p[3] for p in prims], dtype=np.float64),
        porosity=np.array([p[4] for p in prims], dtype=np.float64),
        semantic=np.array([p[5] for p in prims], dtype=np.int64),
        instance=np.zeros(n, dtype=np.int64),
        reflectivity=np.full(n, 0.3),
        texture=np.zeros(n),
    )


# ------------------------------------------------------------------------------- ray caster


def test_ray_hits_boxes_cylinders_ellipsoids_and_ground_at_worked_ranges():
    scene = _scene(
        (BOX, (10, 0, 0), (1, 1, 1), 0.0, 0.0, 50),  # face at x = 9
        (BOX, (0, -10, 0), (1, 1, 1), math.pi / 4, 0.0, 50),  # a corner points at the origin
        (CYLINDER, (0, 5, 0), (0.5, 0.5, 1.0), 0.0, 0.0, 80),  # side at y = 4.5, top at z = 1
        (ELLIPSOID, (-10, 0, 0), (3, 1, 1), math.pi / 2, 0.0, 70),  # long axis turned onto y
        (ELLIPSOID, (0, 0, 6), (1, 2, 3), 0.0, 0.0, 70),  # bottom at z = 3
        (PLANE, (0, 0, -1.73), (0, 0, 0), 0.0, 0.0, -1),
    )
    origins = np.array([[0, 0, 0], [0, 0, 0], [0, 0, 0], [0, 5, 5], [0, 0, 0], [0, 0, 0], [0, 0, 0],
                        [0, 0, 0], [0, 0, 0]], dtype=np.float64)
    dirs = np.array([
        [1, 0, 0],  # box face
        [0, -1, 0],  # yawed box corner: 10 - sqrt(2)
        [0, 1, 0],  # cylinder side
        [0, 0, -1],  # cylinder top cap from above
        [-1, 0, 0],  # yawed ellipsoid: radius 1 along x after the turn
        [0, 0, 1],  # ellipsoid from below
        [1, 0, -1],  # ground at 45 degrees
        [0, 1, 0.5],  # passes over the cylinder (z = 2.25 at y = 4.5) and hits nothing
        [1, 0, 0.2],  # over the box top (z = 1.8 at x = 9)
    ], dtype=np.float64)
    hits = cast_rays(origins, dirs, scene)
    expected = [9.0, 10 - math.sqrt(2), 4.5, 4.0, 9.0, 3.0, 1.73 * math.sqrt(2), np.inf, np.inf]
    np.testing.assert_allclose(hits.ranges, expected, rtol=1e-12, atol=1e-12)
    assert hits.ids.tolist() == [0, 1, 2, 2, 3, 4, 5, -1, -1]


def test_nearest_surface_wins_and_the_sensor_inside_a_box_sees_out():
    scene = _scene(
        (BOX, (20, 0, 0), (1, 3, 3), 0.0, 0.0, 50),
        (BOX, (12, 0, 0), (0.5, 0.5, 0.5), 0.0, 0.0, 10),
        (BOX, (0, 0, 0), (0.5, 0.5, 0.5), 0.0, 0.0, 10),  # contains the origin: never hit from inside
    )
    hits = cast_rays(np.zeros(3), np.array([[1.0, 0, 0], [1.0, 0.1, 0], [-1.0, 0, 0]]), scene)
    np.testing.assert_allclose(hits.ranges[0], 11.5, rtol=1e-12)
    # This ray passes beside the small box (y = 1.15 at x = 11.5) and reaches the wall at x = 19.
    np.testing.assert_allclose(hits.ranges[1], 19 * math.hypot(1, 0.1), rtol=1e-12)
    assert hits.ranges[2] == np.inf
    assert hits.ids.tolist() == [1, 0, -1]


def test_surface_normals_of_worked_hits():
    scene = _scene(
        (BOX, (10, 0, 0), (1, 1, 1), 0.0, 0.0, 50),
        (CYLINDER, (0, 5, 0), (0.5, 0.5, 1.0), 0.3, 0.0, 80),
        (ELLIPSOID, (0, 0, 6), (1, 2, 3), 0.0, 0.0, 70),
        (PLANE, (0, 0, -1.73), (0, 0, 0), 0.0, 0.0, -1),
        (BOX, (0, -10, 0), (1, 1, 1), math.pi / 2, 0.0, 50),
    )
    ids = np.array([0, 1, 1, 2, 3, 4])
    pts = np.array([[9, 0, 0.2], [0, 4.5, 0.3], [0.1, 5.0, 1.0], [0, 0, 3], [5, 5, -1.73], [0.3, -9, 0.1]])
    n = surface_normals(scene, ids, pts)
    np.testing.assert_allclose(n, [[-1, 0, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1], [0, 0, 1], [0, 1, 0]],
                               atol=1e-12)


def test_porous_primitive_lets_its_porosity_through_independently_of_ray_batches():
    scene = _scene((BOX, (10, 0, 0), (0.1, 50, 50), 0.0, 0.3, 70), (BOX, (20, 0, 0), (0.1, 50, 50), 0.0, 0.0, 50))
    rng = np.random.default_rng(0)
    dirs = np.column_stack([np.ones(20000), rng.uniform(-1, 1, 20000), rng.uniform(-1, 1, 20000)])
    hits = cast_rays(np.zeros(3), dirs, scene)
    through = np.mean(hits.ids == 1)
    assert abs(through - 0.3) < 4 * math.sqrt(0.3 * 0.7 / 20000)
    # The same ray (same id) makes the same decision when cast alone.
    for i in (0, 1, 2, 17, 999):
        sub = cast_rays(np.zeros(3), dirs[: i + 1], scene)
        assert sub.ids[i] == hits.ids[i]


@pytest.mark.parametrize("lasers", ["ideal", "calibrated"])
def test_range_image_caster_equals_the_reference_caster_on_a_street_scene(lasers):
    """The culled depth-buffer caster gives exactly the brute-force answer (tilted sensor too, and
    lasers that fire from their own heights at their own azimuth phases)."""
    scene = compose_scene(3)
    tilt = 0.02
    rot = np.array([[math.cos(tilt), 0, math.sin(tilt)], [0, 1, 0], [-math.sin(tilt), 0, math.cos(tilt)]])
    extra = {}
    if lasers == "calibrated":
        rng = np.random.default_rng(0)
        extra = dict(z_offsets=rng.uniform(0.1, 0.25, 64), phases=rng.uniform(0, 2 * math.pi / 96, 64))
    caster = RangeImageCaster(HDL64_ELEVATIONS_DEG, 0.123, 96, rot, **extra)
    caster.add(scene, range(scene.n))
    origins = np.repeat(caster.origins, 96, axis=0)
    ref = cast_rays(origins, caster.wdirs.reshape(-1, 3), scene)
    # The range image skips what lies beyond the sensor's range.
    r_ref = np.where(ref.ranges > MAX_RANGE, np.inf, ref.ranges)
    r_img = np.where(caster.ranges.ravel() > MAX_RANGE, np.inf, caster.ranges.ravel())
    assert np.isfinite(r_ref).mean() > 0.9
    # (cast_rays renormalises the directions: the last bits may differ)
    np.testing.assert_allclose(r_img, r_ref, rtol=1e-9)
    ok = np.isfinite(r_ref)
    np.testing.assert_array_equal(caster.ids.ravel()[ok], ref.ids[ok])


# ------------------------------------------------------------------------------------ scans


def test_same_seed_same_scan_bitwise_and_seeds_differ(sequence):
    again = generate_scan(frame_seed(BASE_SEED, SEQUENCE, 0))
    assert again.points.tobytes() == sequence[0].points.tobytes()
    assert again.labels.tobytes() == sequence[0].labels.tobytes()
    assert sequence[0].points.shape != sequence[1].points.shape or not np.array_equal(
        sequence[0].points, sequence[1].points)


def test_frame_seed_is_stable_across_processes_and_distinct():
    code = "from scan.synth import frame_seed; print(frame_seed(7, '08', 3))"
    outs = set()
    for hs in ("1", "2"):
        env = {**os.environ, "PYTHONHASHSEED": hs}
        outs.add(subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                                check=True).stdout.strip())
    assert outs == {str(frame_seed(7, "08", 3))}
    seeds = {frame_seed(b, s, f) for b in (0, 1) for s in ("00", "08") for f in range(50)}
    assert len(seeds) == 200
    assert all(0 <= s < 2**63 for s in seeds)


def test_scans_look_like_an_hdl64_scan(sequence):
    for scan in sequence:
        p, lab = scan.points, scan.labels
        assert p.dtype == np.float32 and p.ndim == 2 and p.shape[1] == 4
        assert lab.dtype == np.uint32 and lab.shape == (p.shape[0],)
        assert 100_000 <= p.shape[0] <= 130_000
        assert np.isfinite(p).all()
        assert p[:, 3].min() >= 0.0 and p[:, 3].max() <= 1.0
        rng_ = np.linalg.norm(p[:, :3], axis=1)
        assert rng_.max() <= MAX_RANGE + 0.5 and rng_.min() > 0.05
        horizontal = np.hypot(p[:, 0], p[:, 1])
        el = np.degrees(np.arctan2(p[:, 2], horizontal))
        # A laser 0.12-0.23 m above the origin looks up at near things (a verge tree 2.5 m beside
        # the car: up to 10 degrees on a tilted street), not at far ones.
        assert el[horizontal > 4.0].max() < 8.0 and el.max() < 12.0 and el.min() > -25.5
        # Some rays get no return (sky, lost packets, dropout): fewer points than 64 x 2048. An open
        # street can return 96 % of them (real scans reach 125-130k points).
        assert p.shape[0] < 0.97 * 64 * synth.N_AZIMUTH


def test_calibrated_lasers_spread_over_many_elevation_bins(sequence):
    """Seen from the sensor origin, real HDL-64E beams fill about 210-290 bins of 0.1 degree (each
    laser has its own elevation error and height); an ideal sensor fills exactly 64."""
    for scan in sequence:
        p = scan.points
        el = np.degrees(np.arctan2(p[:, 2], np.hypot(p[:, 0], p[:, 1])))
        bins = np.bincount(np.round(el * 10).astype(np.int64) + 300)
        assert 150 <= int(np.sum(bins >= 20)) <= 400
    cal = synth.draw_calibration(np.random.default_rng(0))
    assert np.all(np.diff(cal.elevation_deg) < 0)
    assert 0 < np.abs(cal.elevation_deg - HDL64_ELEVATIONS_DEG).max() <= 0.15
    assert np.all(cal.z_offset[:32] > cal.z_offset[32:].max() - 0.01)  # the upper block sits higher


def test_the_car_body_hides_the_near_returns(sequence):
    """No return within about 2.2 m of the sensor horizontally (real scans: none within 2.5-4 m)."""
    for scan in sequence:
        sem, _ = _split(scan)
        r = np.hypot(scan.points[:, 0], scan.points[:, 1])
        assert r[sem != synth.OUTLIER].min() >= 2.2
        assert np.percentile(r, 1) > 2.4


def test_intensity_is_quantised_with_real_zero_fractions(sequence):
    """Intensities are multiples of 0.01 as in the KITTI files; about 8.5 % of real points are 0
    (31-58 % of car points on the real sets; a dark car returns almost nothing, and three frames
    hold few cars, so the bound is wide), and road intensity falls with range."""
    p = np.concatenate([s.points for s in sequence])
    sem = np.concatenate([_split(s)[0] for s in sequence])
    i = p[:, 3].astype(np.float64)
    np.testing.assert_allclose(i * 100, np.round(i * 100), atol=1e-3)
    assert 0.03 <= np.mean(i == 0) <= 0.15
    assert 0.2 <= np.mean(i[sem == synth.CAR] == 0) <= 0.85
    r = np.hypot(p[:, 0], p[:, 1])
    road = sem == synth.ROAD
    assert i[road & (r > 20)].mean() < 0.8 * i[road & (r < 10)].mean()
    assert i[road].std() > 0.08  # real road: 0.11-0.12
    signs = sem == synth.TRAFFIC_SIGN
    # Retro-reflective faces saturate: 6 % of the sign points of these three frames (many signs are
    # seen edge-on or from behind), 40 % over ten held-out scans; a diffuse sign would give none.
    assert np.mean(i[signs] >= 0.9) > 0.04


def _reflectance_of(sem: int, refl: float, n: int = 200_000) -> np.ndarray:
    """Intensities float64[n] of one material at 8 m, grazing incidence (cos 0.1), laser gain 1."""
    rng = np.random.default_rng(5)
    return reflectance(rng, np.full(n, sem), np.full(n, refl), np.full(n, 0.1), np.full(n, 8.0),
                       np.ones(n), np.zeros(n, bool))


def test_ground_intensities_are_a_tight_hump_with_dark_road_patches():
    """Ground spreads are linear in the reflectivity, with no bright tail: the real sets have
    0.1-0.3 % of road points above 0.5 at 3-15 m, where version 6's log-normal road gave 6 % at
    this reflectivity. A share of the road points are dark patches, most of which read 0 (real
    roads: 7-9 % zeros). Hand-worked: median = refl x 0.1^0.05 (incidence); interquartile range
    = 1.349 x spread x that median; a dark point reads about 0.03 and is dropped with chance
    exp(-0.03 / 0.045) ~ 0.5."""
    inc = 0.1 ** 0.05
    road = _reflectance_of(synth.ROAD, 0.28)
    lit = road[road > 0.1]  # the dark patches read under 0.1
    assert abs(np.median(lit) - 0.28 * inc) < 0.015
    assert np.mean(road > 0.5) < 0.002
    dark_reading = 0.28 * inc * DARK_ROAD_FACTOR
    assert dark_reading < 0.05
    assert DARK_ROAD_SHARE * 0.3 < np.mean(road == 0) < DARK_ROAD_SHARE + 0.02
    walk = _reflectance_of(synth.SIDEWALK, 0.34)
    q25, q50, q75 = np.percentile(walk, [25, 50, 75])
    assert abs(q50 - 0.34 * inc) < 0.01
    assert abs((q75 - q25) - 1.349 * MATERIALS[synth.SIDEWALK][0] * q50) < 0.01
    assert np.mean(walk == 0) < 0.005


def test_ground_is_rough_like_real_pavement(sequence):
    """Residual of a plane fitted to the road at 5-15 m: real 4.6-5.0 cm; an ideal plane gives
    under 1 cm (range noise only)."""
    for scan in sequence:
        sem, _ = _split(scan)
        p = scan.points.astype(np.float64)
        r = np.hypot(p[:, 0], p[:, 1])
        m = (sem == synth.ROAD) & (r > 5) & (r < 15)
        a = np.c_[p[m, 0], p[m, 1], np.ones(int(m.sum()))]
        coef, *_ = np.linalg.lstsq(a, p[m, 2], rcond=None)
        assert 0.015 < np.std(p[m, 2] - a @ coef) < 0.08


def _cell_spread_cm(p: np.ndarray, cell: float = 0.5) -> float:
    """Median over the (cell x cell) m BEV cells holding >= 4 of the points float64[M, 3] of the
    standard deviation of their z, in cm: the fine-scale roughness (slopes barely enter)."""
    ij = np.floor(p[:, :2] / cell).astype(np.int64)
    _, inv, cnt = np.unique(ij[:, 0] * 1_000_003 + ij[:, 1], return_inverse=True, return_counts=True)
    mean = np.bincount(inv, p[:, 2]) / cnt
    sd = np.sqrt(np.bincount(inv, (p[:, 2] - mean[inv]) ** 2) / cnt)
    return float(np.median(sd[cnt >= 4]) * 100)


def test_fine_scale_roughness_is_that_of_real_ground(sequence):
    """Within 0.5 m cells at 4-20 m, real road and sidewalk points spread 0.4-1.1 cm in z and
    terrain 1.2-3.7 cm (the real sample's mown lawn 1.2-1.3, ten KITTI-360 scans 2.8-3.7);
    road rougher than sidewalk (1.6-2.1 cm) teaches a model that smooth ground is sidewalk."""
    spread = {c: [] for c in (synth.ROAD, synth.SIDEWALK, synth.TERRAIN)}
    for scan in sequence:
        sem, _ = _split(scan)
        p = scan.points.astype(np.float64)
        r = np.hypot(p[:, 0], p[:, 1])
        for c in spread:
            m = (sem == c) & (r > 4) & (r < 20)
            spread[c].append(_cell_spread_cm(p[m]))
    road, walk, terrain = (float(np.median(v)) for v in spread.values())
    assert 0.3 < road < 1.2 and 0.3 < walk < 1.2, spread
    assert all(0.6 < t < 5.0 for t in spread[synth.TERRAIN]), spread
    assert terrain > 1.2 * max(road, walk), spread


def test_terrain_roughness_spans_mown_lawns_to_rough_grass():
    """Each surface draws its roughness: some as smooth as the real sample's lawn, some as rough as
    KITTI-360's grass, never outside the documented range."""
    rng = np.random.default_rng(3)
    draws = np.array([terrain_roughness(rng) for _ in range(2000)])
    lo, hi = TERRAIN_ROUGHNESS
    assert lo <= draws.min() and draws.max() <= hi
    assert np.mean(draws < 0.009) > 0.2 and np.mean(draws > 0.025) > 0.1


def test_class_mix_follows_the_published_statistics(sequence):
    """SemanticKITTI (whole dataset): vegetation 27 %, road 20 %, sidewalk 14 %, building 13 %,
    terrain 8 %, fence 7 %, car 4 %. A few scans vary a lot: only the broad shape is checked."""
    sem = np.concatenate([_split(s)[0] for s in sequence])
    frac = {c: float(np.mean(sem == c)) for c in CLASS_RAW_IDS}
    assert frac[synth.CAR] < 0.1
    assert frac[synth.VEGETATION] + frac[synth.TERRAIN] > 2 * frac[synth.CAR]
    assert frac[synth.SIDEWALK] > frac[synth.PARKING] and frac[synth.ROAD] > frac[synth.PARKING]


def test_parking_is_rare_and_vegetation_common_as_published(streets):
    """SemanticKITTI publishes 1.5 % of points as parking and 26.7 % as vegetation; version 7 gave
    about 4 % and 12 %. A street side has a parking lane at PARKING_SIDE_SHARE and marks it
    parking at PARKING_LANE_SHARE; a street without one gets one at the same share (200 composed streets)."""
    marked = sum(any(sd.parking and sd.parking_sem == synth.PARKING for sd in w.sides)
                 for w in (_street("93", i) for i in range(200)))
    q = 1 - (1 - PARKING_SIDE_SHARE * PARKING_LANE_SHARE) ** 2
    expected = 200 * (q + (1 - q) * PARKING_LANE_SHARE)
    assert abs(marked - expected) < 3 * math.sqrt(expected), (marked, expected)
    sem = np.concatenate([_split(s)[0] for s in streets])
    assert np.mean(sem == synth.PARKING) < 0.035 and np.mean(sem == synth.VEGETATION) > 0.12


def test_ground_is_at_minus_173_under_the_sensor(sequence):
    for scan in sequence:
        sem, _ = _split(scan)
        p = scan.points
        near = (sem == synth.ROAD) & (np.hypot(p[:, 0], p[:, 1]) < 6.0)
        assert near.sum() > 1000
        # The street may slope a few degrees against the sensor, and the road is mostly on one
        # side of it, so the height under the sensor is read off the plane of the near road.
        a = np.c_[p[near, 0], p[near, 1], np.ones(int(near.sum()))].astype(np.float64)
        coef, *_ = np.linalg.lstsq(a, p[near, 2].astype(np.float64), rcond=None)
        # The micro-relief (its amplitude 8-15 cm over 3-10 m, sensor.ground_relief) can dip under the car.
        assert abs(coef[2] + 1.73) < 0.15
        assert np.percentile(np.abs(p[near, 2] - a @ coef), 95) < 0.3
        # Sidewalks are a curb above the road (measured against the plane of the road).
        r = np.hypot(p[:, 0], p[:, 1])
        road = (sem == synth.ROAD) & (r < 15.0)
        a = np.c_[p[road, 0], p[road, 1], np.ones(int(road.sum()))]
        coef, *_ = np.linalg.lstsq(a.astype(np.float64), p[road, 2].astype(np.float64), rcond=None)
        sw = (sem == synth.SIDEWALK) & (r < 15.0)
        above = p[sw, 2] - (p[sw, 0] * coef[0] + p[sw, 1] * coef[1] + coef[2])
        assert 0.03 < np.median(above) < 0.3


def _held(frame: int) -> set[int]:
    """The classes scan ``frame`` of the fixture's sequence must hold: all but the rare thing
    classes its street drew as absent."""
    w = _street(SEQUENCE, frame)
    return set(CLASS_RAW_IDS) - set(w.absent)


def test_every_class_the_street_holds_is_in_the_scan(sequence):
    for f, scan in enumerate(sequence):
        sem, _ = _split(scan)
        present = set(np.unique(sem).tolist())
        held = _held(f)
        assert set(CLASS_RAW_IDS) - set(RARE_THING_RATES) <= held
        assert held <= present, sorted(held - present)
        assert not (present & (set(CLASS_RAW_IDS) - held)), "a class the street does not hold has points"


def test_lawns_are_narrow_and_wide():
    """Raised terrain (lawns, verges) comes 1-3 m wide and wider: the real sample's terrain beside
    the sidewalk is a wide raised lawn, which a model that only saw narrow verges calls sidewalk."""
    widths = []
    for i in range(40):
        scene = compose_scene(frame_seed(BASE_SEED, "98", i))
        slab = (scene.kind == BOX) & (scene.semantic == synth.TERRAIN) & (scene.size[:, 2] < 1.0)  # not mounds
        widths.append(2 * scene.size[slab, :2].min(axis=1))
    widths = np.concatenate(widths)
    assert np.mean(widths < 3.0) > 0.2 and np.mean(widths >= 3.0) > 0.2, np.percentile(widths, [10, 50, 90])
    assert widths.max() <= 15.0 + 1e-9


def test_sidewalks_are_real_widths_and_some_junctions_are_at_the_sensor():
    """Sidewalks are 1.5-4.5 m wide, many under 2.2 m (the real sample's are 2-2.5 m); one street
    in five has its cross street within 8 m of the sensor. Counted on 80 composed streets."""
    widths, at_car = [], 0
    for i in range(80):
        w = _street("95", i)
        widths += [sd.sidewalk[1] - sd.sidewalk[0] for sd in w.sides]
        at_car += w.cross is not None and abs(w.cross[0]) <= 8.0
    widths = np.array(widths)
    assert SIDEWALK_WIDTH[0] <= widths.min() and widths.max() <= SIDEWALK_WIDTH[1]
    assert 0.1 < np.mean(widths < 2.2) < 0.5, np.percentile(widths, [10, 50, 90])
    expected = JUNCTION_SHARE * JUNCTION_AT_CAR_SHARE * 80
    assert abs(at_car - expected) < 3 * math.sqrt(expected), (at_car, expected)


def test_at_a_junction_the_open_road_reaches_far_beside_the_sensor():
    """With the cross street at the sensor, the scan holds road 10-20 m to the side within the
    cross road's half width (beyond where any main-street sidewalk starts)."""
    frame = next(f for f in range(200)
                 if (w := _street("94", f)).cross is not None
                 and abs(w.cross[0]) < 3.0 and w.cross[1] > 4.0)
    scan = generate_scan(frame_seed(BASE_SEED, "94", frame))
    sem, _ = _split(scan)
    p = scan.points
    beside = (np.abs(p[:, 0]) < 1.0) & (np.abs(p[:, 1]) > 10.0) & (np.abs(p[:, 1]) < 20.0) & (p[:, 2] < -1.4)
    assert beside.sum() > 20
    assert np.mean(sem[beside] == synth.ROAD) > 0.8, np.unique(sem[beside], return_counts=True)


def _ground_reflectivities(scene: Scene) -> tuple[float, float]:
    """(road, sidewalk) mean reflectivity of a composed street: its asphalt rectangle and its
    sidewalk slabs (one value per street each)."""
    lay = scene.layout
    road = np.unique(lay.reflectivity[(lay.semantic == synth.ROAD) & (lay.only_over < 0)])
    sw = np.unique(scene.reflectivity[(scene.kind == BOX) & (scene.semantic == synth.SIDEWALK)])
    assert road.size == 1 and sw.size == 1, (road, sw)
    return float(road[0]), float(sw[0])


def test_road_and_sidewalk_reflectivities_overlap():
    """Intensity alone does not tell road from sidewalk: in some streets the asphalt is brighter
    than the sidewalk, though on average it is darker (as on the real sets)."""
    draws = np.array([_ground_reflectivities(compose_scene(frame_seed(BASE_SEED, "97", i)))
                      for i in range(80)])
    road, sw = draws[:, 0], draws[:, 1]
    assert ROAD_REFLECTIVITY[0] <= road.min() and road.max() <= ROAD_REFLECTIVITY[1]
    assert SIDEWALK_REFLECTIVITY[0] <= sw.min() and sw.max() <= SIDEWALK_REFLECTIVITY[1]
    assert 0.03 < np.mean(road > sw) < 0.4, np.mean(road > sw)
    assert road.mean() < sw.mean() - 0.05


def test_signs_are_mostly_not_retro_reflective_and_some_are_low_boards():
    """Sign faces are retro-reflective at RETRO_SIGN_SHARE, backs never; boards on two posts, over
    0.9 m wide, put some sign faces below 1.5 m. Counted on the primitives of 60 composed streets."""
    faces, low_boards = [], 0
    for i in range(60):
        scene = compose_scene(frame_seed(BASE_SEED, "96", i))
        sign = scene.semantic == synth.TRAFFIC_SIGN
        faces.append(scene.reflectivity[sign])
        board = sign & (scene.size[:, 1] > 0.45)  # half width: single signs are at most 0.45 m
        low_boards += int(np.sum(board & (scene.center[:, 2] - scene.size[:, 2] - synth.GROUND_Z < 1.5)))
    refl = np.concatenate(faces)
    retro = np.mean(refl >= RETRO_REFLECTIVITY)
    # Each sign has a face and a back: about half of the plates are faces, half of those retro.
    assert abs(retro - RETRO_SIGN_SHARE / 2) < 0.1, retro
    assert low_boards > 5


def _trunk_clearances(scene) -> np.ndarray:
    """Per street-tree trunk (radius above the small trees' 0.14 m): a lower bound on the height
    of the vegetation over its axis, above the trunk's foot (metres; inf when none is over it).
    Each canopy ellipsoid counts from its lowest point, wherever its centre is."""
    veg = np.flatnonzero((scene.semantic == synth.VEGETATION) & (scene.kind == synth.ELLIPSOID))
    out = []
    for t in np.flatnonzero((scene.semantic == synth.TRUNK) & (scene.size[:, 0] > 0.14)):
        foot = scene.center[t, 2] - scene.size[t, 2] + 0.05  # trunks start 5 cm into the ground
        d = np.hypot(*(scene.center[veg, :2] - scene.center[t, :2]).T)
        over = veg[d < np.maximum(scene.size[veg, 0], scene.size[veg, 1])]
        low = scene.center[over, 2] - scene.size[over, 2]
        out.append(low.min() - foot if low.size else np.inf)
    return np.array(out)


def test_street_trees_have_clear_trunks():
    """Most street trees start their canopy 1.5 m or more above the ground, and a fair share above
    the top beam's 2.5-3 m at 20-40 m, as on the real sample; trunks are as thick as its 0.45 m.
    Counted on the primitives of 60 composed streets (conifers, 15 %, keep low canopies; a
    neighbouring canopy over a trunk counts too). Version 6 had 14 % and 0 %."""
    clear, radius = [], []
    for i in range(60):
        scene = compose_scene(frame_seed(BASE_SEED, "95", i))
        clear.append(_trunk_clearances(scene))
        radius.append(scene.size[scene.semantic == synth.TRUNK, 0])
    clear, radius = np.concatenate(clear), np.concatenate(radius)
    assert clear.size > 100
    assert np.mean(clear >= STREET_TREE_CLEARANCE[0] - 0.01) > 0.65, np.mean(clear >= 1.5)
    assert np.mean(clear >= 3.0) > 0.2, np.mean(clear >= 3.0)
    assert radius.max() <= STREET_TREE_RADIUS[1] and np.mean(radius > 0.2) > 0.2


def test_rare_things_are_in_some_scans_at_their_rates():
    """Each rare thing class is drawn per street at its rate (binomial bounds over 400 streets,
    far wider than 4 sigma); a car is in every street."""
    n = 400
    held = {c: 0 for c in RARE_THING_RATES}
    for i in range(n):
        w = _street("99", i)
        for c in held:
            held[c] += c not in w.absent
        assert synth.CAR not in w.absent
    for c, p in RARE_THING_RATES.items():
        sd = (n * p * (1 - p)) ** 0.5
        assert abs(held[c] - n * p) < 4.5 * sd, (c, held[c], n * p)


def test_labels_survive_the_learning_map(sequence):
    for f, scan in enumerate(sequence):
        sem, inst = _split(scan)
        learn = map_raw_to_learning(sem)
        ignored = learn == 0
        np.testing.assert_array_equal(ignored, np.isin(sem, [0, 1]))
        assert ignored.mean() < 0.04  # real: 1.9 % unlabeled, 1 % other-object
        held = set(map_raw_to_learning(np.array(sorted(_held(f)))).tolist())
        assert set(np.unique(learn[~ignored]).tolist()) == held
        assert set(np.unique(sem).tolist()) <= set(CLASS_RAW_IDS) | {0, 1}


def test_instances_are_unique_per_scan_and_only_on_things(streets):
    fractions = []
    for scan in streets:
        sem, inst = _split(scan)
        thing = np.isin(sem, THING_RAW_IDS)
        assert (inst[thing] > 0).all()
        assert (inst[~thing] == 0).all()
        ids = np.unique(inst[thing])
        # 1..K, each with points, each of one class.
        np.testing.assert_array_equal(ids, np.arange(1, ids.size + 1))
        for i in ids:
            assert np.unique(sem[inst == i]).size == 1
        # Rare things are drawn per street (version 5 on), but every street holds a seen car.
        assert ids.size >= 1 and synth.CAR in set(sem[thing].tolist())
        fractions.append(thing.mean())
    # Real scans range from a car or two to crowded streets (SemanticKITTI: things 0-30 %).
    assert all(0.0 < f < 0.5 for f in fractions), fractions
    assert 0.02 < float(np.mean(fractions)) < 0.35  # published: about 4.8 % things


def _min_gaps(scan: synth.SynthScan, cls: int) -> list[float]:
    """For each instance of ``cls``, the 2-D distance to the nearest other instance of ``cls`` (m)."""
    sem, inst = _split(scan)
    pts = {int(i): scan.points[(inst == i) & (sem == cls), :2] for i in np.unique(inst[sem == cls])}
    out = []
    for i, a in pts.items():
        best = np.inf
        for j, b in pts.items():
            if i != j:
                a_s, b_s = a[:: max(1, a.shape[0] // 300)], b[:: max(1, b.shape[0] // 300)]
                best = min(best, float(np.min(np.linalg.norm(a_s[:, None] - b_s[None], axis=2))))
        out.append(best)
    return out


def test_the_hard_cases_of_the_paper_occur(streets):
    """Cars parked bumper to bumper and pedestrians standing close together."""
    car_gaps = [g for s in streets for g in _min_gaps(s, synth.CAR)]
    person_gaps = [g for s in streets for g in _min_gaps(s, synth.PERSON)]
    assert sum(g < 1.5 for g in car_gaps) >= 2
    assert sum(g < 0.8 for g in person_gaps) >= 2


# -------------------------------------------------------------------------------------- CLI


@pytest.mark.parametrize("form", [["--sequences", "00,08"], ["--sequences", "00", "--sequences", "08"],
                                  ["-s", "00, 08"]])
def test_cli_takes_sequences_as_scan_eval_does(tmp_path, form):
    out = tmp_path / "o"
    res = CliRunner().invoke(main, [str(out), *form, "--frames", "1", "--seed", "3"])
    assert res.exit_code == 0, res.output
    assert sorted(p.name for p in (out / "sequences").iterdir()) == ["00", "08"]


def test_cli_writes_the_tree_that_generate_scan_makes(tmp_path, sequence):
    from scan.runtime.io import read_bin, read_label

    out = tmp_path / "synth"
    res = CliRunner().invoke(main, [str(out), "--sequences", "00,08", "--frames", "1", "--seed",
                                    str(BASE_SEED)])
    assert res.exit_code == 0, res.output
    files = sorted(str(p.relative_to(out)) for p in out.rglob("*") if p.is_file())
    assert files == ["sequences/00/labels/000000.label", "sequences/00/velodyne/000000.bin",
                     "sequences/08/labels/000000.label", "sequences/08/velodyne/000000.bin", "synth.json"]
    expected = {"00": sequence[0], "08": generate_scan(frame_seed(BASE_SEED, "08", 0))}
    total = 0
    for seq, scan in expected.items():
        pts = read_bin(out / "sequences" / seq / "velodyne" / "000000.bin")
        lab = read_label(out / "sequences" / seq / "labels" / "000000.label")
        np.testing.assert_array_equal(pts, scan.points)
        np.testing.assert_array_equal(lab, scan.labels)
        total += pts.shape[0]
    meta = json.loads((out / "synth.json").read_text())
    assert meta["seed"] == BASE_SEED and meta["sequences"] == ["00", "08"] and meta["frames"] == 1
    assert meta["version"] == synth.SYNTH_VERSION
    last = res.output.strip().splitlines()[-1]
    assert last.startswith("wrote 2 scans") and f"{total:,} points" in last


@pytest.mark.parametrize("args, message", [
    (["--frames", "0"], "0 is not in the range"),
    (["--sequences", "8"], "'8' is not two digits"),
    (["--sequences", "00", "08"], "unexpected extra argument"),  # one convention: 08 is a second OUT
    (["--sequences", "00,ab"], "'ab' is not two digits"),
    (["--sequences", "0a"], "'0a' is not two digits"),
    (["--sequences", "00", "--sequences", "00"], "given twice"),
])
def test_cli_rejects_bad_arguments_and_writes_nothing(tmp_path, args, message):
    out = tmp_path / "o"
    res = CliRunner().invoke(main, [str(out), *args])
    assert res.exit_code == 2
    assert message in res.output
    assert not out.exists()


def test_write_synthetic_dataset_validates_before_writing(tmp_path):
    with pytest.raises(ValueError, match="frames must be >= 1"):
        synth.write_synthetic_dataset(tmp_path / "a", ["00"], 0, 1)
    with pytest.raises(ValueError, match="'123' is not two digits"):
        synth.write_synthetic_dataset(tmp_path / "a", ["123"], 1, 1)
    assert not (tmp_path / "a").exists()
