"""Datasets of synthetic scans: stable per-frame seeds and the SemanticKITTI tree writer."""

from __future__ import annotations

import hashlib
import json
import logging
import re
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import replace
from pathlib import Path

import numpy as np

from scan.synth.drive import FRAME_DT, DriveWorld, compose_drive
from scan.synth.generate import generate_scan
from scan.synth.scene import MAX_RANGE, SynthScan
from scan.synth.sensors import DEFAULT_SENSOR, SensorSpec, get_sensor

logger = logging.getLogger(__name__)

#: Bumped whenever a seed would produce a different scan.
SYNTH_VERSION = 8


def frame_seed(base_seed: int, sequence: str, frame: int) -> int:
    """Seed of scan ``frame`` of ``sequence`` under ``base_seed`` (stable across runs, 63 bits)."""
    key = f"scan-synth/v{SYNTH_VERSION}/{int(base_seed)}/{sequence}/{int(frame)}".encode()
    return int.from_bytes(hashlib.blake2b(key, digest_size=8).digest(), "little") >> 1


def sensor_meta(spec: SensorSpec) -> dict:
    """The ``sensor`` entry of ``synth.json``: beams, columns, height, the range returns are cut at;
    the name and intensity unit for every sensor but the default (whose entry predates the table)."""
    meta: dict = {"beams": spec.beams, "azimuth_steps": spec.columns, "height_m": spec.height_m,
                  "max_range_m": MAX_RANGE}
    if spec.name != DEFAULT_SENSOR:
        meta.update(name=spec.name, intensity=spec.intensity, intensity_max=spec.intensity_max)
    return meta


def drive_seed(base_seed: int, sequence: str) -> int:
    """Seed of the drive of ``sequence`` under ``base_seed`` (stable across runs, 63 bits)."""
    key = f"scan-synth/v{SYNTH_VERSION}/drive/{int(base_seed)}/{sequence}".encode()
    return int.from_bytes(hashlib.blake2b(key, digest_size=8).digest(), "little") >> 1


#: Mounting heights (m) ``mount_heights`` accepts: above the simulated car's roof (its top is
#: 1.31 m above the road, ``street``'s ego box) and below a mast.
MOUNT_HEIGHT_LIMITS_M = (1.4, 4.0)


def check_mount_range(heights: tuple[float, float]) -> tuple[float, float]:
    """(lo, hi) metres, validated: finite, lo <= hi, both within ``MOUNT_HEIGHT_LIMITS_M``."""
    lo, hi = (float(v) for v in heights)
    a, b = MOUNT_HEIGHT_LIMITS_M
    if not (np.isfinite(lo) and np.isfinite(hi) and a <= lo <= hi <= b):
        raise ValueError(f"mounting heights {lo:g}:{hi:g} m: expected lo <= hi, both within {a:g}-{b:g} m")
    return lo, hi


def mount_heights(seed: int, sequence: str, frames: int, heights: tuple[float, float], *, drive: bool = False
                  ) -> np.ndarray:
    """float64[frames] mounting heights (m, to the millimetre) drawn uniformly from ``heights`` (lo, hi):
    one per scan, or one for the whole sequence with ``drive`` (a sensor does not move on its car).
    Stable across runs, and apart from the scans' own seeds, so the draw does not change a scan's
    street."""
    lo, hi = check_mount_range(heights)

    def draw(what: str) -> float:
        key = f"scan-synth/v{SYNTH_VERSION}/height/{int(seed)}/{sequence}/{what}".encode()
        u = int.from_bytes(hashlib.blake2b(key, digest_size=8).digest(), "little") / 2.0 ** 64
        return round(lo + (hi - lo) * u, 3)

    if drive:
        return np.full(int(frames), draw("drive"))
    return np.array([draw(str(f)) for f in range(int(frames))])


#: float64[4, 4] velodyne-to-camera transform written as ``Tr`` in a drive's ``calib.txt``: the
#: axis change of KITTI (camera x right, y down, z forward) with its camera about 0.29 m ahead of
#: and 0.05 m below the scanner. There is no camera; it only fixes the frame of ``poses.txt``.
TR_VELO_TO_CAM = np.array([[0.0, -1.0, 0.0, -0.012], [0.0, 0.0, -1.0, -0.054], [1.0, 0.0, 0.0, -0.292],
                           [0.0, 0.0, 0.0, 1.0]])
#: The nominal pinhole written as P0..P3 (KITTI's focal length and centre, no baselines).
_P_NOMINAL = np.array([[718.856, 0.0, 607.1928, 0.0], [0.0, 718.856, 185.2157, 0.0], [0.0, 0.0, 1.0, 0.0]])


def _rows(m: np.ndarray) -> str:
    """The first three rows of a 4x4 (or a 3x4) as one line of 12 numbers, KITTI's layout."""
    return " ".join(f"{x:.9e}" for x in np.asarray(m, dtype=np.float64)[:3, :4].reshape(-1))


def kitti_camera_poses(velo_poses: np.ndarray) -> np.ndarray:
    """float64[F, 4, 4] camera-frame poses (``poses.txt``) of velodyne-frame poses float64[F, 4, 4]:
    ``Tr @ P @ Tr^-1``, so that a point p of scan k is ``Tr^-1 @ poses[k] @ Tr @ p`` in scan 0's frame."""
    return TR_VELO_TO_CAM @ velo_poses @ np.linalg.inv(TR_VELO_TO_CAM)


def _write_drive_files(root: Path, velo_poses: np.ndarray, times: np.ndarray) -> None:
    """``poses.txt``, ``times.txt`` and ``calib.txt`` of one sequence, as SemanticKITTI stores them."""
    from scan.runtime.io import atomic_write_bytes

    poses = "".join(_rows(p) + "\n" for p in kitti_camera_poses(velo_poses))
    atomic_write_bytes(root / "poses.txt", poses.encode())
    atomic_write_bytes(root / "times.txt", "".join(f"{t:.6e}\n" for t in times).encode())
    calib = "".join(f"P{i}: {_rows(_P_NOMINAL)}\n" for i in range(4)) + f"Tr: {_rows(TR_VELO_TO_CAM)}\n"
    atomic_write_bytes(root / "calib.txt", calib.encode())


_SEQ_RE = re.compile(r"^\d\d$")


def check_sequences(sequences: Sequence[str]) -> tuple[str, ...]:
    """Validated sequence names: two digits each, no repeats. Raises ValueError naming the bad one."""
    seqs = tuple(str(s) for s in sequences)
    if not seqs:
        raise ValueError("no sequences given (expected names like 00 08)")
    for s in seqs:
        if not _SEQ_RE.match(s):
            raise ValueError(f"sequence {s!r} is not two digits (expected e.g. 00, 08)")
    dup = sorted({s for s in seqs if seqs.count(s) > 1})
    if dup:
        raise ValueError(f"sequence(s) given twice: {', '.join(dup)}")
    return seqs


def synthetic_sequence(seq: str, frames: int, seed: int, spec: SensorSpec, drive: bool,
                       heights: np.ndarray | None = None) -> tuple[Iterator[SynthScan], DriveWorld | None]:
    """The scans of one sequence (made one at a time) and its drive (None for independent scans).

    heights: float64[frames] mounting heights (m, ``mount_heights``) instead of ``spec.height_m``;
    a drive takes the first.
    """
    def at(f: int) -> SensorSpec:
        return spec if heights is None else replace(spec, height_m=float(heights[f]))

    if not drive:
        return (generate_scan(frame_seed(seed, seq, f), at(f)) for f in range(frames)), None
    world = compose_drive(drive_seed(seed, seq), frames, at(0))
    return (world.frame(f) for f in range(frames)), world


def write_synthetic_dataset(out: Path, sequences: Sequence[str], frames: int, seed: int, *,
                            sensor: str = DEFAULT_SENSOR, drive: bool = False,
                            mount_height: tuple[float, float] | None = None,
                            progress: Callable[[int], None] | None = None) -> int:
    """Write a SemanticKITTI tree of synthetic scans under ``out``; returns the number written.

    Files: ``out/sequences/XX/velodyne/NNNNNN.bin`` and ``out/sequences/XX/labels/NNNNNN.label`` for
    frames 0..frames-1 of each sequence, scan = ``generate_scan(frame_seed(seed, XX, frame), sensor)``,
    plus ``out/synth.json`` (generator version, seed, sequences, frames, sensor). With ``drive``
    each sequence is one drive, ``compose_drive(drive_seed(seed, XX), frames, sensor)`` (instance
    ids kept over it), and gets ``poses.txt``, ``times.txt`` and ``calib.txt``. ``mount_height``
    (lo, hi) metres mounts the sensor at heights drawn from that range (``mount_heights``: per scan,
    per drive with ``drive``) instead of the sensor's usual one; ``synth.json`` records each scan's
    under ``sensor.mount_heights_m`` (sequence -> list of metres). Every file is
    written atomically. ``progress``, if given, is called after each scan with the number written
    so far.
    """
    from scan.runtime.io import atomic_write_bytes, write_bin, write_label

    spec = get_sensor(sensor)
    seqs = check_sequences(sequences)
    if int(frames) < 1:
        raise ValueError(f"frames must be >= 1, got {frames}")
    heights = {seq: None if mount_height is None else mount_heights(seed, seq, frames, mount_height, drive=drive)
               for seq in seqs}
    out = Path(out)
    done = 0
    t0 = time.perf_counter()
    for seq in seqs:
        root = out / "sequences" / seq
        scans, world = synthetic_sequence(seq, int(frames), seed, spec, drive, heights[seq])
        for f, scan in enumerate(scans):
            write_bin(root / "velodyne" / f"{f:06d}.bin", scan.points)
            write_label(root / "labels" / f"{f:06d}.label", scan.labels)
            done += 1
            logger.debug("wrote %s/%06d (%d points)", seq, f, scan.points.shape[0])
            if progress is not None:
                progress(done)
        if world is not None:
            _write_drive_files(root, world.poses, world.times)
            turn = "straight" if world.turn is None else "turns " + ("left" if world.turn.side > 0 else "right")
            logger.info("drive %s: %.0f m at %.1f-%.1f m/s, %s, %d moving things", seq,
                        float(np.sum(world.speeds[:-1]) * FRAME_DT), world.speeds.min(), world.speeds.max(), turn,
                        len(world.velocities))
    meta = {
        "generator": "scan.synth",
        "version": SYNTH_VERSION,
        "seed": int(seed),
        "sequences": list(seqs),
        "frames": int(frames),
        "frame_seed": "blake2b-64('scan-synth/v{version}/{seed}/{sequence}/{frame}') >> 1",
        "sensor": sensor_meta(spec),
    }
    if mount_height is not None:
        meta["sensor"].update(mount_height_range_m=list(check_mount_range(mount_height)),
                              mount_heights_m={seq: h.tolist() for seq, h in heights.items()})
    if drive:
        del meta["frame_seed"]
        meta["drive"] = {"rate_hz": round(1.0 / FRAME_DT),
                         "seed": "blake2b-64('scan-synth/v{version}/drive/{seed}/{sequence}') >> 1"}
    atomic_write_bytes(out / "synth.json", (json.dumps(meta, indent=2) + "\n").encode())
    logger.info("wrote %d synthetic scans to %s in %.1f s", done, out, time.perf_counter() - t0)
    return done
