"""Shared fixtures: one exported small SCAN model per test session and a few synthetic scans.

torch, onnx and the exporter are imported inside the fixtures, so test files that need none of them
(I/O, post-processing, evaluation) do not pay for importing torch.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from helpers import (MODEL_SEED, NO_SAMPLE, REAL_SCAN, SAMPLE_ROOT, SESSION_CONFIG_CHANGES, SESSION_EXTRA_METADATA,
                     SYNTH_SEEDS, ExportedModel)

# torch's OpenMP workers spin while idle; on a shared 2-core machine that starves everything else
# (forwards 10-100x slower). Set before any test imports torch.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


def pytest_report_header(config: pytest.Config) -> str:
    """One line at the top of every run: whether the real-data tests run, and on what."""
    if REAL_SCAN.is_file():
        return f"real-data tests: on {SAMPLE_ROOT}"
    return f"real-data tests: SKIPPED, {NO_SAMPLE}"


def pytest_terminal_summary(terminalreporter: Any) -> None:
    """The same line at the end when the real-data tests were skipped (shown under -q too)."""
    if not REAL_SCAN.is_file():
        terminalreporter.write_line(f"real-data tests: SKIPPED, {NO_SAMPLE}", yellow=True)


def _write_every_format(pts: np.ndarray, folder: Path, stem: str = "p") -> dict[str, Path]:
    """``pts`` (float32[N, 4]) written in every format of the reader table, by hand from the formats'
    specifications (not by the code under test): format name → file, named ``stem`` + its suffix."""
    pts = np.ascontiguousarray(pts[:, :4], dtype="<f4")
    n = pts.shape[0]
    folder.mkdir(parents=True, exist_ok=True)
    files = {"kitti": folder / f"{stem}.bin", "nuscenes": folder / f"{stem}.pcd.bin", "npy": folder / f"{stem}.npy",
             "pcd": folder / f"{stem}.pcd", "ply": folder / f"{stem}.ply"}
    pts.tofile(files["kitti"])
    np.concatenate([pts, np.zeros((n, 1), "<f4")], 1).tofile(files["nuscenes"])
    np.save(files["npy"], pts)
    files["pcd"].write_bytes(f"VERSION 0.7\nFIELDS x y z intensity\nSIZE 4 4 4 4\nTYPE F F F F\nWIDTH {n}\n"
                             f"HEIGHT 1\nPOINTS {n}\nDATA binary\n".encode() + pts.tobytes())
    files["ply"].write_bytes(f"ply\nformat binary_little_endian 1.0\nelement vertex {n}\nproperty float x\n"
                             "property float y\nproperty float z\nproperty float intensity\nend_header\n".encode()
                             + pts.tobytes())
    return files


@pytest.fixture
def write_every_format():
    """``write(pts, folder, stem="p") -> {format name: file}``: a scan in every readable format."""
    return _write_every_format



@pytest.fixture(scope="session")
def exported_small(tmp_path_factory: pytest.TempPathFactory) -> ExportedModel:
    """A random-initialised ``ScanConfig.small()`` model (torch seed 0, no instance filtering)
    exported once per session."""
    import torch

    from scan.export.onnx_export import export_onnx
    from scan.model import ScanModel
    from scan.runtime.config import ScanConfig

    torch.manual_seed(MODEL_SEED)
    model = ScanModel(ScanConfig.small().replace(**SESSION_CONFIG_CHANGES)).eval()
    path = export_onnx(model, tmp_path_factory.mktemp("model") / "scan_small.onnx",
                       extra_metadata=SESSION_EXTRA_METADATA)
    return ExportedModel(model=model, onnx_path=path)


@pytest.fixture(scope="session")
def synth_scans() -> list[np.ndarray]:
    """Three full synthetic scans, float32[~90k, 4] each (seeds ``SYNTH_SEEDS``)."""
    from scan.synth import generate_scan

    return [generate_scan(seed).points for seed in SYNTH_SEEDS]


@pytest.fixture(scope="session")
def small_scans(synth_scans: list[np.ndarray]) -> list[np.ndarray]:
    """The synthetic scans cropped to every 4th point (~22k points each), for fast tests."""
    return [np.ascontiguousarray(s[::4]) for s in synth_scans]


@pytest.fixture(scope="session")
def tiny_scans(synth_scans: list[np.ndarray]) -> list[np.ndarray]:
    """The synthetic scans cropped to every 16th point (~5.6k points each), for the CLI tests."""
    return [np.ascontiguousarray(s[::16]) for s in synth_scans]


@pytest.fixture(scope="session")
def real_scan() -> np.ndarray:
    """The real SemanticKITTI sample scan float32[123389, 4]; skips when the sample is absent."""
    if not REAL_SCAN.is_file():
        pytest.skip(NO_SAMPLE)
    from scan.runtime.io import read_bin

    return read_bin(REAL_SCAN)


@pytest.fixture(scope="session")
def predictor(exported_small: ExportedModel) -> Any:
    """One ``Predictor`` (2 intra-op threads) on the session model, shared by the tests."""
    from scan.runtime.predictor import Predictor

    return Predictor(exported_small.onnx_path, threads=2)


