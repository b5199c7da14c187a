"""Datasets of synthetic scans: stable per-frame seeds and the SemanticKITTI tree writer."""

from __future__ import annotations

import hashlib
import json
import logging
import re
import time
from collections.abc import Callable, Sequence
from pathlib import Path

from scan.synth.generate import generate_scan
from scan.synth.scene import MAX_RANGE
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


def write_synthetic_dataset(out: Path, sequences: Sequence[str], frames: int, seed: int, *,
                            sensor: str = DEFAULT_SENSOR, progress: Callable[[int], None] | None = None) -> int:
    """Write a SemanticKITTI tree of synthetic scans under ``out``; returns the number written.

    Files: ``out/sequences/XX/velodyne/NNNNNN.bin`` and ``out/sequences/XX/labels/NNNNNN.label`` for
    frames 0..frames-1 of each sequence, scan = ``generate_scan(frame_seed(seed, XX, frame), sensor)``,
    plus ``out/synth.json`` (generator version, seed, sequences, frames, sensor). Every file is
    written atomically. ``progress``, if given, is called after each scan with the number written
    so far.
    """
    from scan.runtime.io import atomic_write_bytes, write_bin, write_label

    spec = get_sensor(sensor)
    seqs = check_sequences(sequences)
    if int(frames) < 1:
        raise ValueError(f"frames must be >= 1, got {frames}")
    out = Path(out)
    done = 0
    t0 = time.perf_counter()
    for seq in seqs:
        root = out / "sequences" / seq
        for f in range(int(frames)):
            scan = generate_scan(frame_seed(seed, seq, f), spec)
            write_bin(root / "velodyne" / f"{f:06d}.bin", scan.points)
            write_label(root / "labels" / f"{f:06d}.label", scan.labels)
            done += 1
            logger.debug("wrote %s/%06d (%d points)", seq, f, scan.points.shape[0])
            if progress is not None:
                progress(done)
    meta = {
        "generator": "scan.synth",
        "version": SYNTH_VERSION,
        "seed": int(seed),
        "sequences": list(seqs),
        "frames": int(frames),
        "frame_seed": "blake2b-64('scan-synth/v{version}/{seed}/{sequence}/{frame}') >> 1",
        "sensor": sensor_meta(spec),
    }
    atomic_write_bytes(out / "synth.json", (json.dumps(meta, indent=2) + "\n").encode())
    logger.info("wrote %d synthetic scans to %s in %.1f s", done, out, time.perf_counter() - t0)
    return done
