"""The spinning LiDARs ``scan-synth`` simulates, from their published datasheets and calibrations.

One frozen ``SensorSpec`` per sensor in ``SENSORS``; ``HDL-64E`` (SemanticKITTI's) is the default
and the only one whose per-laser layout (two blocks, laser heights) is modelled in detail
(``scan.synth.sensor.draw_calibration``). The others get small per-laser elevation errors around
their nominal table and fire from one optical centre.

What the table does not change: the street world ends about 85 m from the sensor, so returns are
cut at ``scene.MAX_RANGE`` (80 m) for every sensor even where the datasheet range is longer; the
reflectance model is the one fitted to KITTI reflectance (``scan.synth.sensor.reflectance``) and
is only rescaled and quantised to each sensor's unit (``SensorSpec.report_intensity``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

DEFAULT_SENSOR = "HDL-64E"


@dataclass(frozen=True)
class SensorSpec:
    """One spinning LiDAR.

    elevations: its beams' nominal elevations, degrees, top first (strictly descending; H beams).
    columns: azimuth steps (firings of every beam) per revolution at 10 Hz.
    max_range_m: the datasheet's range (m); the synthetic world cuts returns at 80 m anyway.
    height_m: the usual mounting height above the road (m).
    intensity: what the sensor reports as intensity, in words; ``intensity_max`` is the largest
    value it reports and ``intensity_step`` its quantisation (1 for integer units).
    elevation_error_deg: per-laser calibration spread (degrees, one sigma) around the nominal table.
    source: where the figures come from.
    """

    name: str
    elevations: tuple[float, ...]
    columns: int
    max_range_m: float
    height_m: float
    intensity: str
    intensity_max: float
    intensity_step: float
    elevation_error_deg: float
    source: str

    @property
    def beams(self) -> int:
        """Number of beams (rings)."""
        return len(self.elevations)

    @property
    def elevations_deg(self) -> np.ndarray:
        """float64[H] nominal elevations, degrees, top first."""
        return np.asarray(self.elevations, dtype=np.float64)

    @property
    def min_spacing_deg(self) -> float:
        """Smallest gap (degrees) between neighbouring beams."""
        return float(np.min(-np.diff(self.elevations_deg)))

    def report_intensity(self, kitti: np.ndarray) -> np.ndarray:
        """Intensity float64[M] in this sensor's unit from KITTI reflectance (float64[M] in [0, 0.99],
        multiples of 0.01): linear onto [0, intensity_max], quantised to ``intensity_step``."""
        if self.intensity_max == KITTI_INTENSITY_MAX and self.intensity_step == KITTI_INTENSITY_STEP:
            return kitti
        v = np.round(kitti / KITTI_INTENSITY_MAX * self.intensity_max / self.intensity_step) * self.intensity_step
        return np.clip(v, 0.0, self.intensity_max)


#: KITTI's reflectance: 0.00, 0.01, ..., 0.99.
KITTI_INTENSITY_MAX, KITTI_INTENSITY_STEP = 0.99, 0.01
_VELODYNE_INTENSITY = ("calibrated reflectivity, 8-bit integer 0-255 (0-100 diffuse, 101-255 retro-reflectors)",
                       255.0, 1.0)


def _uniform(top: float, bottom: float, n: int) -> tuple[float, ...]:
    return tuple(float(x) for x in np.linspace(top, bottom, n))


# An upper block of 32 lasers at ~1/3 degree and a lower block of 32 at ~1/2 degree (+2 to -24.9
# degrees, HDL-64E S2 user manual); the exact values are the generator's: its scans depend on them bit for bit.
_HDL64 = tuple(float(x) for x in np.concatenate([np.linspace(2.0, -8.33, 32), np.linspace(-8.87, -24.9, 32)]))
# HDL-32E user's manual, "Laser firing sequence" table (DSR vertical angles): -30.67 to +10.67 in
# steps of 1.33 (the manual's rounded values).
_HDL32 = (10.67, 9.33, 8.0, 6.67, 5.33, 4.0, 2.67, 1.33, 0.0, -1.33, -2.67, -4.0, -5.33, -6.66, -8.0, -9.33,
          -10.67, -12.0, -13.33, -14.67, -16.0, -17.33, -18.67, -20.0, -21.33, -22.67, -24.0, -25.33, -26.66,
          -28.0, -29.33, -30.67)
# VLP-32C user manual, vertical angle per laser id (sorted): -25 to +15, densest (1/3 degree) near
# the horizon.
_VLP32C = (15.0, 10.333, 7.0, 4.667, 3.333, 2.333, 1.667, 1.333, 1.0, 0.667, 0.333, 0.0, -0.333, -0.667, -1.0,
           -1.333, -1.667, -2.0, -2.333, -2.667, -3.0, -3.333, -3.667, -4.0, -4.667, -5.333, -6.148, -7.254,
           -8.843, -11.31, -15.639, -25.0)
# Hesai Pandar128E3X: the default angle correction (elevation per channel) that Hesai's Pandar128
# SDK and ROS driver ship: +14.4 to -25.0 degrees, 0.125 degree spacing from +2 to -6.
_PANDAR128 = (
    14.436, 13.535, 13.08, 12.624, 12.163, 11.702, 11.237, 10.771, 10.301, 9.83, 9.355, 8.88, 8.401, 7.921,
    7.437, 6.954, 6.467, 5.98, 5.487, 4.997, 4.501, 4.009, 3.509, 3.014, 2.512, 2.014, 1.885, 1.761, 1.637,
    1.511, 1.386, 1.258, 1.13, 1.009, 0.88, 0.756, 0.63, 0.505, 0.379, 0.251, 0.124, 0.0, -0.129, -0.254, -0.38,
    -0.506, -0.632, -0.76, -0.887, -1.012, -1.141, -1.266, -1.393, -1.519, -1.646, -1.773, -1.901, -2.027,
    -2.155, -2.282, -2.409, -2.535, -2.662, -2.789, -2.916, -3.044, -3.172, -3.299, -3.425, -3.552, -3.68,
    -3.806, -3.933, -4.062, -4.19, -4.318, -4.444, -4.571, -4.698, -4.824, -4.951, -5.081, -5.209, -5.336,
    -5.463, -5.589, -5.717, -5.843, -5.968, -6.099, -6.607, -7.118, -7.624, -8.135, -8.64, -9.149, -9.652,
    -10.16, -10.664, -11.17, -11.67, -12.174, -12.672, -13.173, -13.668, -14.166, -14.658, -15.154, -15.643,
    -16.135, -16.62, -17.108, -17.59, -18.073, -18.548, -19.031, -19.501, -19.981, -20.445, -20.92, -21.379,
    -21.85, -22.304, -22.77, -23.219, -23.68, -24.123, -25.016,
)
_OUSTER_INTENSITY = ("signal: photon counts, 16-bit integer (about 1-6000 in street scenes)", 6000.0, 1.0)

#: The sensors ``scan-synth --sensor`` knows, by name.
SENSORS: dict[str, SensorSpec] = {s.name: s for s in (
    SensorSpec("HDL-64E", _HDL64, 2048, 120.0, 1.73, "KITTI reflectance, 0.00-0.99 in steps of 0.01",
               KITTI_INTENSITY_MAX, KITTI_INTENSITY_STEP, 0.06,
               "HDL-64E S2 user manual (+2 to -24.9 deg, 120 m); KITTI's mounting (1.73 m) and its 2048-column "
               "range images"),
    SensorSpec("HDL-32E", _HDL32, 2170, 100.0, 1.84, *_VELODYNE_INTENSITY, 0.03,
               "HDL-32E user's manual (32 lasers, 41.3 deg, 100 m, one firing cycle per 46.08 us: 2170 a "
               "revolution at 10 Hz); nuScenes LIDAR_TOP calibration (1.84 m)"),
    SensorSpec("VLP-16", _uniform(15.0, -15.0, 16), 1808, 100.0, 1.8, *_VELODYNE_INTENSITY, 0.03,
               "VLP-16 user manual (+-15 deg in 2 deg steps, 100 m, 55.296 us firing cycle: 1808 a revolution "
               "at 10 Hz); a roof mount"),
    SensorSpec("VLP-32C", _VLP32C, 1808, 200.0, 1.8, *_VELODYNE_INTENSITY, 0.03,
               "VLP-32C user manual (vertical angle table, 200 m, 55.296 us firing cycle); a roof mount"),
    SensorSpec("OS1-64", _uniform(21.2, -21.2, 64), 1024, 120.0, 1.8, *_OUSTER_INTENSITY, 0.01,
               "Ouster OS1 datasheet (42.4 deg uniform, 120 m at 80 % reflectivity, 1024 x 10 Hz mode, "
               "+-0.01 deg angular accuracy); a roof mount"),
    SensorSpec("OS1-128", _uniform(21.2, -21.2, 128), 1024, 120.0, 1.8, *_OUSTER_INTENSITY, 0.01,
               "Ouster OS1 datasheet (42.4 deg uniform, 120 m, 1024 x 10 Hz mode); a roof mount"),
    SensorSpec("OS2-128", _uniform(11.25, -11.25, 128), 1024, 240.0, 2.0, *_OUSTER_INTENSITY, 0.01,
               "Ouster OS2 datasheet (22.5 deg uniform, 240 m, 1024 x 10 Hz mode); a high roof mount (trucks)"),
    SensorSpec("Pandar128", _PANDAR128, 3600, 200.0, 1.9, "reflectivity, 8-bit integer 0-255", 255.0, 1.0, 0.02,
               "Hesai Pandar128E3X datasheet (-25 to +15 deg, 0.1 deg at 10 Hz: 3600 columns, 200 m) and the "
               "default angle correction of Hesai's Pandar128 SDK; a roof mount"),
)}


def get_sensor(name: str) -> SensorSpec:
    """The ``SENSORS`` entry named ``name`` (case-insensitive); ValueError listing the known names."""
    for key, spec in SENSORS.items():
        if key.lower() == str(name).lower():
            return spec
    raise ValueError(f"unknown sensor {name!r} (known: {', '.join(SENSORS)})")
