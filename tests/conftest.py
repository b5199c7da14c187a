"""Shared fixtures: one exported small SCAN model per test session and a few synthetic scans.

torch, onnx and the exporter are imported inside the fixtures, so test files that need none of them
(I/O, post-processing, evaluation) do not pay for importing torch.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest

# torch's OpenMP workers spin while idle; on a shared 2-core machine that starves everything else
# (forwards 10-100x slower). Set before any test imports torch.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

#: Environment variable naming the real SemanticKITTI sample's root (the folder holding sequences/).
SAMPLE_ENV = "SCAN_LPS_SAMPLE_DIR"
#: The real sample (one scan with panoptic labels, never copied into the repository): $SCAN_LPS_SAMPLE_DIR,
#: else the shared data folder beside the checkout.
SAMPLE_ROOT = Path(os.environ.get(SAMPLE_ENV) or
                   Path(__file__).resolve().parents[2] / "shared" / "data" / "semantickitti-sample")
REAL_SCAN = SAMPLE_ROOT / "sequences" / "00" / "velodyne" / "000000.bin"
REAL_LABEL = SAMPLE_ROOT / "sequences" / "00" / "labels" / "000000.label"
#: The reason every real-data test gives when it skips.
NO_SAMPLE = f"real SemanticKITTI sample not found at {REAL_SCAN} (set {SAMPLE_ENV} to its root)"


def pytest_report_header(config: pytest.Config) -> str:
    """One line at the top of every run: whether the real-data tests run, and on what."""
    if REAL_SCAN.is_file():
        return f"real-data tests: on {SAMPLE_ROOT}"
    return f"real-data tests: SKIPPED, {NO_SAMPLE}"


def pytest_terminal_summary(terminalreporter: Any) -> None:
    """The same line at the end when the real-data tests were skipped (shown under -q too)."""
    if not REAL_SCAN.is_file():
        terminalreporter.write_line(f"real-data tests: SKIPPED, {NO_SAMPLE}", yellow=True)

#: Seeds of the three session synthetic scans.
SYNTH_SEEDS = (101, 102, 103)
#: Seed of ``torch.manual_seed`` before building the session model.
MODEL_SEED = 0
#: ``extra_metadata`` of the session model's export (test_export checks it arrives in the file).
SESSION_EXTRA_METADATA = {"training": {"data": "none: random initialisation", "steps": 0}}
#: The session model's post-processing: an untrained model's instances are small and weak, so the
#: instance filter is off and the tests see some.
SESSION_CONFIG_CHANGES = {"min_instance_points": 1, "instance_min_score": 0.0, "small_instance_points": 0}


@dataclass(frozen=True)
class ExportedModel:
    """A torch model (eval mode) and the ONNX file exported from it."""

    model: Any  # scan.model.ScanModel; typed loosely so that this module does not import torch
    onnx_path: Path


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


def points_in_cells(cells: np.ndarray, config: Any, rng: np.random.Generator) -> np.ndarray:
    """One point per s-cell of ``cells`` int[n, 3], at least 0.1 voxel from the cell's faces: float32[n, 4]."""
    lo = np.asarray(config.range_min)
    vs = np.asarray(config.voxel_size)
    u = rng.uniform(0.1, 0.9, size=(len(cells), 3))
    xyz = lo + (np.asarray(cells, np.float64) + u) * vs
    return np.concatenate([xyz, rng.uniform(0, 1, (len(cells), 1))], axis=1).astype(np.float32)


def feeds_to_torch(feeds: dict[str, np.ndarray]) -> dict[str, Any]:
    """Contract arrays (numpy) → CPU torch tensors sharing their memory."""
    import torch

    return {k: torch.from_numpy(v) for k, v in feeds.items()}


def check_feeds(feeds: dict[str, np.ndarray], config: Any) -> None:
    """Raise ValueError naming the first array whose name, dtype or fixed sizes break the contract
    (``scan.runtime.contract.input_specs(config)``, config a ``ScanConfig``)."""
    from scan.runtime.contract import CONTRACT_VERSION, input_specs

    specs = input_specs(config)
    missing = [s.name for s in specs if s.name not in feeds]
    extra = sorted(set(feeds) - {s.name for s in specs})
    if missing or extra:
        raise ValueError(f"feeds differ from contract v{CONTRACT_VERSION}: missing {missing}, extra {extra}")
    for s in specs:
        a = feeds[s.name]
        if str(a.dtype) != s.dtype or a.ndim != len(s.shape):
            raise ValueError(f"{s.name}: expected {s.dtype}{list(s.shape)}, got {a.dtype}{list(a.shape)}")
        for d, want in zip(a.shape, s.shape):
            if isinstance(want, int) and d != want:
                raise ValueError(f"{s.name}: expected {s.dtype}{list(s.shape)}, got {a.dtype}{list(a.shape)}")
