"""The pre-processing gives the same output as its frozen oracle implementation, bit for bit.

``oracle_preprocess.py`` is a frozen copy of ``runtime/preprocess.py`` as it was before it was made
faster. Every field of ``Prepared`` (every feed, ``in_range``, ``points_xyz``, ``batch``, the voxel
and BEV coordinates) must have the same names in the same order, dtypes, shapes and bytes, on the
real sample, the synthetic scans, an empty and a one-point scan, voxels of more than 1,024 points,
points exactly on cell faces, batches of scans, and both presets. The oracle's own correctness is
covered by the brute-force tests in ``test_preprocess.py``, which it passed when it was frozen.

Every test runs on both pre-processing paths, numpy and compiled (the C extension; skipped where
it was not built, a failure under ``SCAN_LPS_REQUIRE_COMPILED=1``).
"""

from __future__ import annotations

import sys

import numpy as np
import pytest

import oracle_preprocess
from compiled_path import require_compiled
from helpers import CONFIGS, PAPER, SMALL, assert_same, crowded_scan, face_points
from scan.runtime.config import ScanConfig
from scan.runtime.preprocess import BACKENDS, Prepared, preprocess

#: The path ``check`` runs (set per test by the ``backend`` fixture).
BACKEND = "numpy"


@pytest.fixture(autouse=True, params=BACKENDS)
def backend(request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch) -> str:
    """Each test once per pre-processing path."""
    if request.param == "compiled":
        require_compiled()
    monkeypatch.setattr(sys.modules[__name__], "BACKEND", request.param)
    return request.param



def check(points: np.ndarray, config: ScanConfig, batch: np.ndarray | None = None) -> Prepared:
    """Run ``BACKEND`` and the oracle on the same input and compare them; return the former's output."""
    got = preprocess(points, config, batch=batch, backend=BACKEND)
    assert_same(got, oracle_preprocess.preprocess(points, config, batch=batch))
    return got


@pytest.mark.parametrize("name", sorted(CONFIGS))
def test_real_scan_matches_oracle(real_scan: np.ndarray, name: str) -> None:
    prep = check(real_scan, CONFIGS[name])
    assert prep.voxel_coords[0].shape[0] > 30000  # the real grid sizes, not a degenerate case


def test_synthetic_scans_match_oracle(synth_scans: list[np.ndarray]) -> None:
    for s in synth_scans:
        check(s, SMALL)


def test_intensity_free_model_matches_oracle(small_scans: list[np.ndarray]) -> None:
    prep = check(small_scans[0], SMALL.replace(use_intensity=False))
    assert not prep.feeds["point_features"][:, 3].any()


@pytest.mark.parametrize("name", sorted(CONFIGS))
def test_empty_and_one_point_scans_match_oracle(name: str) -> None:
    config = CONFIGS[name]
    check(np.zeros((0, 4), np.float32), config)
    check(np.array([[100.0, 0.0, 0.0, 0.5]], np.float32), config)  # nothing in range
    prep = check(np.array([[1.0, 2.0, -1.0, 0.5]], np.float32), config)
    assert prep.voxel_coords[0].shape == (1, 4)


def test_crowded_voxels_match_oracle() -> None:
    prep = check(crowded_scan(np.random.default_rng(7)), SMALL)
    assert prep.feeds["pool_pts_10"].shape[0] == 2  # two voxels in the capped 1024-point bucket


@pytest.mark.parametrize("name", sorted(CONFIGS))
def test_points_on_cell_faces_match_oracle(name: str) -> None:
    config = CONFIGS[name]
    prep = check(face_points(config, np.random.default_rng(11)), config)
    assert 0 < prep.in_range.shape[0] < face_points(config, np.random.default_rng(11)).shape[0]


def test_small_box_grid_matches_oracle() -> None:
    """A grid of a single lookup window (every other test's grid has several)."""
    box = ScanConfig(range_min=(0.0, 0.0, 0.0), range_max=(4.8, 4.8, 2.4))
    rng = np.random.default_rng(3)
    pts = np.concatenate([rng.uniform(0, 4.8, (3000, 3)) * [1, 1, 0.5], rng.uniform(0, 1, (3000, 1))], axis=1)
    check(pts.astype(np.float32), box)
    check(face_points(box, rng, 300), box)


def test_batches_match_oracle(small_scans: list[np.ndarray]) -> None:
    """Two scans (lookup windows over one grid per scan) and eight (more cells than a dense lookup
    takes: the sorting fallback)."""
    rng = np.random.default_rng(5)
    two = np.concatenate(small_scans[:2])
    check(two, SMALL, np.repeat(np.arange(2), [len(s) for s in small_scans[:2]]))
    parts = [s[rng.permutation(len(s))[:1500]] for s in small_scans] * 3
    parts = parts[:8]
    ids = np.repeat([0, 1, 2, 3, 5, 6, 7, 9], [len(p) for p in parts])  # with unused ids
    check(np.concatenate(parts), PAPER, ids)
