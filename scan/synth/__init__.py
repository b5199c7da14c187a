"""A synthetic, labelled SemanticKITTI-like LiDAR world (numpy only).

There is no SemanticKITTI download on the machines this project is built on, so training and tests
use scans made here: a procedural street scene (road, parking, sidewalks, terrain, buildings,
fences, vegetation, trees, poles, signs, and the eight thing classes placed where they belong) is
ray cast with a simulated 64-beam spinning sensor modelled on the HDL-64E of SemanticKITTI.

The package, by concern:

* ``scene``: class ids, primitive kinds, the ``Scene`` and ``GroundLayout`` types, ``SynthScan``.
* ``raycast``: analytic ray casting (the reference ``cast_rays`` and the ``RangeImageCaster``).
* ``sensors``: the table of simulated LiDARs (``SENSORS``: beam elevations, columns, range,
  mounting height, intensity unit per sensor; the HDL-64E is the default).
* ``sensor``: the sensor model: per-laser calibration (the HDL-64E's in detail), the car-body
  blind zone, rough ground, range noise, dropout and the reflectance model that gives the intensity.
* ``objects``: vehicles, people, two-wheelers, trees, poles, signs, clutter.
* ``street``: the street world that places them.
* ``generate``: one scan (``generate_scan``), with every class its street holds made visible.
* ``drive``: drives (``compose_drive``): the sensor moves through one street at 10 Hz, traffic and
  walkers move, instance ids last over the drive, with the sensor's poses.
* ``junction``: turns at junctions: the quarter-circle path and the cross street's arm.
* ``dataset``: per-frame seeds and the SemanticKITTI tree writers behind ``scan-synth`` (scans, and
  drives with ``poses.txt``, ``times.txt``, ``calib.txt``).

Conventions (as SemanticKITTI):

* Sensor frame: origin at the sensor, x forward, y left, z up, metres; the sensor is mounted
  ``SENSOR_HEIGHT`` = 1.73 m above the road, so the road lies at z = -1.73.
* ``SynthScan.points``: float32[N, 4] x, y, z (m), intensity in [0, 1]; points are ordered ring by
  ring (top beam first), azimuth increasing within a ring, like a range image read row by row.
* ``SynthScan.labels``: uint32[N], raw semantic id in the low 16 bits, instance id in the high
  16 bits; instance ids are 1..K within a scan for the eight thing classes and 0 for stuff. A rider
  (bicyclist, motorcyclist) is the person and the two-wheeler as one instance of the rider class.

Everything random comes from one ``np.random.default_rng(seed)``: a seed gives the same scan,
bit for bit, on every run.
"""

from scan.synth.dataset import (
    SYNTH_VERSION, check_sequences, drive_seed, frame_seed, synthetic_sequence, write_synthetic_dataset,
)
from scan.synth.drive import DriveWorld, compose_drive
from scan.synth.generate import compose_scene, generate_scan
from scan.synth.raycast import RangeImageCaster, RayHits, beam_directions, cast_rays, pass_through, surface_normals
from scan.synth.scene import (
    BICYCLE, BICYCLIST, BOX, BUILDING, CAR, CLASS_RAW_IDS, CYLINDER, ELLIPSOID, FENCE, GROUND_Z, MAX_RANGE,
    MIN_RANGE, MOTORCYCLE, MOTORCYCLIST, OTHER_GROUND, OTHER_VEHICLE, OUTLIER, PARKING, PERSON, PLANE, POLE,
    ROAD, SEM_ABSORB, SEM_GROUND, SENSOR_HEIGHT, SIDEWALK, STUFF_RAW_IDS, TERRAIN, THING_RAW_IDS,
    TRAFFIC_SIGN, TRUCK, TRUNK, UNLABELED, VEGETATION, GroundLayout, Scene, SynthScan,
)
from scan.synth.sensor import (
    HDL64_ELEVATIONS_DEG, INTENSITY_STEP, N_AZIMUTH, RANGE_NOISE_STD, LaserCalibration, draw_calibration,
)
from scan.synth.sensors import DEFAULT_SENSOR, SENSORS, SensorSpec, get_sensor

__all__ = [
    "SYNTH_VERSION", "check_sequences", "drive_seed", "frame_seed", "synthetic_sequence", "write_synthetic_dataset",
    "DriveWorld", "compose_drive", "compose_scene",
    "generate_scan", "RangeImageCaster", "RayHits", "beam_directions", "cast_rays", "pass_through",
    "surface_normals", "BICYCLE", "BICYCLIST", "BOX", "BUILDING", "CAR", "CLASS_RAW_IDS", "CYLINDER",
    "ELLIPSOID", "FENCE", "GROUND_Z", "MAX_RANGE", "MIN_RANGE", "MOTORCYCLE", "MOTORCYCLIST",
    "OTHER_GROUND", "OTHER_VEHICLE", "OUTLIER", "PARKING", "PERSON", "PLANE", "POLE", "ROAD",
    "SEM_ABSORB", "SEM_GROUND", "SENSOR_HEIGHT", "SIDEWALK", "STUFF_RAW_IDS", "TERRAIN", "THING_RAW_IDS",
    "TRAFFIC_SIGN", "TRUCK", "TRUNK", "UNLABELED", "VEGETATION", "GroundLayout", "Scene", "SynthScan",
    "HDL64_ELEVATIONS_DEG", "INTENSITY_STEP", "N_AZIMUTH", "RANGE_NOISE_STD", "LaserCalibration", "draw_calibration",
    "DEFAULT_SENSOR", "SENSORS", "SensorSpec", "get_sensor",
]
