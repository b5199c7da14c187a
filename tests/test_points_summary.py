"""The compiled input summary (``_postprocess_c.points_summary``) against a brute-force loop, and
``inputs.prepare_points`` on the compiled and the numpy path: the same points, rows, warnings and
errors."""

from __future__ import annotations

import logging
import math

import numpy as np
import pytest

from compiled_path import require_compiled_searches
from scan.runtime import cleanup
from scan.runtime.config import ScanConfig
from scan.runtime.inputs import InputRangeError, IntensityPolicy, prepare_points
from scan.runtime.metadata import InputSpec

SPEC = InputSpec("reflectance", (0.0, 1.0), "SemanticKITTI reflectance (remission)")


def brute_summary(points: np.ndarray) -> tuple[int, int, float, float]:
    """Row by row in Python: the rows at (0, 0, 0), the finite intensities of the others, min, max."""
    origin, vals = 0, []
    for x, y, z, v in points[:, :4].tolist():
        if x == 0 and y == 0 and z == 0:
            origin += 1
        elif math.isfinite(v):
            vals.append(v)
    return origin, len(vals), min(vals, default=math.inf), max(vals, default=-math.inf)


def messy_scan(n: int, seed: int, cols: int = 4) -> np.ndarray:
    """float32[n, cols]: intensities in [0, 1) with no-return rows (+0 and -0), NaN and infinite
    coordinates and intensities sprinkled in."""
    rng = np.random.default_rng(seed)
    pts = rng.uniform(-40, 40, (n, cols)).astype(np.float32)
    pts[:, 3] = rng.uniform(0, 1, n).astype(np.float32)
    pick = rng.choice(n, size=n // 4, replace=False)
    q = np.array_split(pick, 6)
    pts[q[0], :3] = 0.0
    pts[q[1], :3] = np.float32(-0.0)
    pts[q[2], 3] = np.nan
    pts[q[3], 3] = rng.choice([np.inf, -np.inf], q[3].size)
    pts[q[4], rng.integers(0, 3, q[4].size)] = np.nan
    pts[q[5], :2] = 0.0  # z stays: not a no-return point
    return pts


@pytest.mark.parametrize("seed", range(4))
def test_summary_matches_a_loop(seed):
    require_compiled_searches()
    pts = messy_scan(2000 + seed, seed, cols=4 + seed % 3)
    kernels = cleanup.compiled_kernels()
    for view in (pts, pts[::3], pts[:, :4], pts[:0], pts[:1]):
        assert kernels.points_summary(view) == brute_summary(view)
    pts[: pts.shape[0] // 2, :3] = 0.0
    pts[pts.shape[0] // 2:, 3] = np.nan
    assert kernels.points_summary(pts) == brute_summary(pts)


def test_summary_of_signed_intensities_in_every_lane():
    """Negative, signed-zero and extreme intensities at every row of a group of four and in the tail."""
    require_compiled_searches()
    kernels = cleanup.compiled_kernels()
    rng = np.random.default_rng(9)
    edge = np.float32([-5.5, -0.0, 0.0, 3.25, -np.finfo(np.float32).max, np.finfo(np.float32).max,
                       -np.finfo(np.float32).tiny, np.inf, np.nan])
    for n in range(1, 14):
        for _ in range(6):
            pts = rng.uniform(-40, 40, (n, 4)).astype(np.float32)
            pts[:, 3] = rng.choice(edge, n)
            pts[rng.random(n) < 0.2, :3] = 0.0
            assert kernels.points_summary(pts) == brute_summary(pts), pts


def both_paths(points: np.ndarray, policy: IntensityPolicy, monkeypatch) -> list[tuple]:
    """prepare_points on the compiled path, then on the numpy path."""
    out = [prepare_points(points, policy, name="scan.bin")]
    with monkeypatch.context() as m:
        m.setattr(cleanup, "_compiled", None)
        out.append(prepare_points(points, policy, name="scan.bin"))
    return out


@pytest.mark.parametrize("scale, mode", [(1.0, "as-is"), (0.5, "as-is"), (300.0, "as-is"), (1.0, "none")])
@pytest.mark.parametrize("with_origin", [False, True])
@pytest.mark.parametrize("bad", [False, True])
def test_prepare_points_same_on_both_paths(scale, mode, with_origin, bad, monkeypatch, caplog):
    require_compiled_searches()
    pts = messy_scan(3000, 7)
    if not with_origin:
        pts = pts[~((pts[:, 0] == 0) & (pts[:, 1] == 0) & (pts[:, 2] == 0))]
    if bad:
        pts[5, 3] = np.float32(1.5)
    policy = IntensityPolicy(SPEC, ScanConfig(), scale=scale, mode=mode)
    with caplog.at_level(logging.WARNING, logger="scan.runtime.inputs"):
        (fed_c, rows_c, warn_c), (fed_n, rows_n, warn_n) = both_paths(pts, policy, monkeypatch)
    assert fed_c.tobytes() == fed_n.tobytes()
    assert (rows_c is None) == (rows_n is None) == (not with_origin)
    if with_origin:
        assert np.array_equal(rows_c, rows_n)
    assert warn_c == warn_n and len(warn_c) == int(mode == "as-is" and (scale > 1 or bad and 1.5 * scale > 1))
    assert [r.message for r in caplog.records][:len(warn_c)] == [r.message for r in caplog.records][len(warn_c):]


def test_strict_error_is_the_same_on_both_paths(monkeypatch):
    require_compiled_searches()
    pts = messy_scan(500, 3)
    pts[9, 3] = np.float32(-0.25)
    policy = IntensityPolicy(SPEC, ScanConfig(), strict=True)
    texts = []
    for compiled in (True, False):
        with monkeypatch.context() as m:
            if not compiled:
                m.setattr(cleanup, "_compiled", None)
            with pytest.raises(InputRangeError) as err:
                prepare_points(pts, policy, name="scan.bin")
        texts.append(str(err.value))
    assert texts[0] == texts[1] and "scan.bin" in texts[0] and "-0.25" in texts[0]


def test_only_non_finite_intensities_pass_and_other_dtypes_take_numpy(monkeypatch):
    require_compiled_searches()
    pts = messy_scan(300, 5)
    pts[:, 3] = np.nan
    policy = IntensityPolicy(SPEC, ScanConfig(), strict=True)
    (fed_c, _, warn_c), (fed_n, _, warn_n) = both_paths(pts, policy, monkeypatch)
    assert warn_c == warn_n == [] and fed_c.tobytes() == fed_n.tobytes()
    wide = messy_scan(300, 6).astype(np.float64)
    wide[0, 3] = 2.0
    (_, rows_c, warn_c), (_, rows_n, warn_n) = both_paths(wide, IntensityPolicy(SPEC, ScanConfig()), monkeypatch)
    assert np.array_equal(rows_c, rows_n) and warn_c == warn_n and len(warn_c) == 1
