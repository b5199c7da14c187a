"""The compiled pre-processing (the C extension) gives the numpy path's output, bit for bit.

The numpy path is the reference (itself checked against the frozen oracle in
``test_preprocess_oracle.py``): every field of ``Prepared``, every feed's name, order, dtype, shape
and bytes, on the same corpus: the real sample in both presets, synthetic scans, empty and
one-point scans, voxels over 1,024 points, points on cell faces, NaN and infinities, batches; and
on both neighbour lookups (column masks and the merge that large grids fall back to).
"""

from __future__ import annotations

import numpy as np
import pytest
from compiled_path import require_compiled

require_compiled(module_level=True)

from helpers import CONFIGS, PAPER, SMALL, assert_same, crowded_scan, face_points  # noqa: E402

from scan.runtime import _preprocess_c, preprocess_compiled  # noqa: E402
from scan.runtime.config import ScanConfig  # noqa: E402
from scan.runtime.preprocess import Prepared, preprocess, resolve_backend, sparse_align  # noqa: E402
from scan.runtime.voxel_hash import group_keys  # noqa: E402


def check(points: np.ndarray, config: ScanConfig, batch: np.ndarray | None = None) -> Prepared:
    """Run both paths on the same input and compare them; return the compiled path's output."""
    got = preprocess(points, config, batch=batch, backend="compiled")
    assert_same(got, preprocess(points, config, batch=batch, backend="numpy"))
    return got


@pytest.fixture(params=["columns", "merge"])
def lookup(request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch) -> str:
    """Both neighbour lookups: column masks (the default) and the merge (no column table)."""
    if request.param == "merge":
        monkeypatch.setattr(preprocess_compiled, "MAX_COLUMN_VOXELS", 0)
    return request.param


@pytest.mark.parametrize("name", sorted(CONFIGS))
def test_real_scan_matches_numpy(real_scan: np.ndarray, name: str, lookup: str) -> None:
    prep = check(real_scan, CONFIGS[name])
    assert prep.voxel_coords[0].shape[0] > 30000


def test_synthetic_scans_match_numpy(synth_scans: list[np.ndarray]) -> None:
    for s in synth_scans:
        check(s, SMALL)


def test_intensity_variants_match_numpy(small_scans: list[np.ndarray]) -> None:
    """No intensity, a scale, and intensities of -0.0, 0, 1 and beyond (the clip's edges)."""
    pts = small_scans[0].copy()
    pts[:6, 3] = [-0.0, 0.0, 1.0, np.nextafter(np.float32(1), np.float32(2)), -3.0, 300.0]
    assert not check(pts, SMALL.replace(use_intensity=False)).feeds["point_features"][:, 3].any()
    check(pts, SMALL.replace(intensity_unit=1 / 255))
    check(pts, SMALL)


@pytest.mark.parametrize("name", sorted(CONFIGS))
def test_empty_and_one_point_scans_match_numpy(name: str, lookup: str) -> None:
    config = CONFIGS[name]
    check(np.zeros((0, 4), np.float32), config)
    check(np.array([[100.0, 0.0, 0.0, 0.5]], np.float32), config)
    assert check(np.array([[1.0, 2.0, -1.0, 0.5]], np.float32), config).voxel_coords[0].shape == (1, 4)


def test_crowded_voxels_match_numpy() -> None:
    assert check(crowded_scan(np.random.default_rng(7)), SMALL).feeds["pool_pts_10"].shape[0] == 2


@pytest.mark.parametrize("name", sorted(CONFIGS))
def test_points_on_cell_faces_and_non_finite_match_numpy(name: str, lookup: str) -> None:
    config = CONFIGS[name]
    pts = face_points(config, np.random.default_rng(11))
    assert 0 < check(pts, config).in_range.shape[0] < pts.shape[0]


def test_small_box_and_extra_columns_match_numpy() -> None:
    """A one-window grid, float64 input with a fifth column, and a grid whose z has one cell."""
    box = ScanConfig(range_min=(0.0, 0.0, 0.0), range_max=(4.8, 4.8, 2.4))
    rng = np.random.default_rng(3)
    pts = np.concatenate([rng.uniform(0, 4.8, (3000, 3)) * [1, 1, 0.5], rng.uniform(0, 1, (3000, 2))], axis=1)
    check(pts, box)
    check(face_points(box, rng, 300), box)
    flat = ScanConfig(range_min=(0.0, 0.0, 0.0), range_max=(4.8, 4.8, 0.1), voxel_size=(0.2, 0.2, 0.1))
    check(pts.astype(np.float32) * [1, 1, 0.01, 1, 1], flat)


def test_batches_match_numpy(small_scans: list[np.ndarray], lookup: str) -> None:
    rng = np.random.default_rng(5)
    two = np.concatenate(small_scans[:2])
    check(two, SMALL, np.repeat(np.arange(2), [len(s) for s in small_scans[:2]]))
    parts = ([s[rng.permutation(len(s))[:1500]] for s in small_scans] * 3)[:8]
    ids = np.repeat([0, 1, 2, 3, 5, 6, 7, 9], [len(p) for p in parts])  # with unused ids
    check(np.concatenate(parts), PAPER, ids)
    # A batch whose last scans keep no point (they are out of range): the padded grid's scan count.
    far = np.array([[500.0, 0.0, 0.0, 0.5]] * 3, np.float32)
    check(np.concatenate([small_scans[0], far]), SMALL, np.repeat([0, 4], [len(small_scans[0]), 3]))


def test_grouping_matches_numpy_with_duplicates_and_wide_keys() -> None:
    """The radix sort groups like ``group_keys`` (sources by key, in index order within a key),
    also for keys too wide to pack with their index (the sorting fallback)."""
    rng = np.random.default_rng(2)
    for cells, n in ((7, 50), (1 << 20, 5000), (1 << 40, 3000), (1 << 61, 100)):
        keys = rng.integers(0, cells, n) if cells > 1000 else rng.integers(0, cells, n)
        keys[: n // 3] = keys[n // 3: 2 * (n // 3)]  # many duplicates
        want = group_keys(keys, cells)
        got = preprocess_compiled._grouped(keys, cells)
        for g, w in zip(got, (want.keys, want.sources, want.runs)):
            assert g.dtype == w.dtype and np.array_equal(g, w)


def test_column_window_edges_match_numpy(lookup: str) -> None:
    """The neighbour columns' window of three x steps: occupied x rows with gaps of one and two
    rows, single rows, the grid's first and last x, y and z cells, and scans of a batch whose rows
    meet (scan b's last x beside scan b + 1's first)."""
    box = ScanConfig(range_min=(0.0, 0.0, 0.0), range_max=(3.2, 3.2, 1.6))  # a 16 x 16 x 16 s-grid
    grid = np.array(box.grid_shape(1))
    rng = np.random.default_rng(13)
    cells = []
    for x in (0, 1, 2, 4, 7, 8, 11, 15):  # gaps of 1, 2 and 0 rows
        ys = np.unique(np.concatenate([[0, grid[1] - 1], rng.integers(0, grid[1], 6)]))
        for y in ys:
            zs = np.unique(np.concatenate([[0, grid[2] - 1], rng.integers(0, grid[2], 3)]))
            cells += [(x, y, z) for z in zs]
    cells = np.array(cells)
    pts = np.concatenate([(cells + 0.5) * 0.2, rng.uniform(0, 1, (len(cells), 1))], axis=1).astype(np.float32)
    check(pts, box)
    last_row = pts[cells[:, 0] == grid[0] - 1]
    first_row = pts[cells[:, 0] == 0]
    batch = np.concatenate([pts, last_row, first_row, pts[::3]])
    ids = np.repeat([0, 1, 2, 4], [len(pts), len(last_row), len(first_row), len(pts[::3])])
    check(batch, box, ids)


def test_grouping_of_runs_of_equal_keys() -> None:
    """Consecutive equal keys (runs of 1 to 9, as consecutive points of a scan in one voxel), the
    same key in separate runs, and a single run."""
    rng = np.random.default_rng(4)
    for n in (1, 7, 3000):
        keys = np.repeat(rng.integers(0, 50, n), rng.integers(1, 10, n))
        for k in (keys, np.full(17, 5, np.int64)):
            want = group_keys(k, 64)
            got = preprocess_compiled._grouped(k, 64)
            for g, w in zip(got, (want.keys, want.sources, want.runs)):
                assert np.array_equal(g, w)


def test_coarse_keys_match_numpy() -> None:
    """Coarse keys by a shift (factors that are powers of two) and by division (others)."""
    rng = np.random.default_rng(8)
    coords = np.concatenate([rng.integers(0, 3, (500, 1)), rng.integers(0, 40, (500, 3))], axis=1)
    coords[:3, 1:] = 0
    for factor in (1, 2, 3, 4, 5):
        grid = tuple(int(g) for g in -(-np.array([40, 40, 40]) // factor))
        want, want_grid = sparse_align(coords, factor, grid)
        got, got_grid = preprocess_compiled.coarse_keys(coords, factor, grid, int(coords[:, 0].max()) + 1)
        assert np.array_equal(got, want) and got_grid == want_grid


def test_backend_names() -> None:
    assert resolve_backend("auto") == "compiled"
    assert resolve_backend(None) == "compiled"
    assert resolve_backend("numpy") == "numpy"
    with pytest.raises(ValueError, match="pre-processing must be one of"):
        resolve_backend("fast")


def test_kept_feeds_are_never_overwritten(small_scans: list[np.ndarray]) -> None:
    """A scan's feeds live in a block that later scans reuse only once nothing refers to them: kept
    feeds stay the numpy path's, and dropped ones give their block to the next scan."""
    a, b = small_scans[0], small_scans[1]
    kept = preprocess(a, SMALL, backend="compiled")
    for scan in (b, a[::-1], b):
        preprocess(scan, SMALL, backend="compiled")
    assert_same(kept, preprocess(a, SMALL, backend="numpy"))
    del kept
    arena = preprocess_compiled._arena()
    block = id(arena.block)  # the id only: a reference would keep the block in use
    again = preprocess(b, SMALL, backend="compiled")  # the last scan's feeds were dropped: its block
    assert id(arena.block) == block and again.feeds["point_features"].base is arena.block
    assert_same(again, preprocess(b, SMALL, backend="numpy"))
    newer = preprocess(a, SMALL, backend="compiled")  # ``again`` is kept: a new block
    assert id(arena.block) != block
    assert_same(again, preprocess(b, SMALL, backend="numpy"))
    assert_same(newer, preprocess(a, SMALL, backend="numpy"))


def test_fields_kept_in_results_are_not_in_the_scans_block(small_scans: list[np.ndarray]) -> None:
    """The kept rows, coordinates and batch end up in results that callers keep (``PanopticResult``):
    they must not pin the block that the next scan's feeds reuse."""
    prep = preprocess(small_scans[0], SMALL, backend="compiled")
    block = preprocess_compiled._arena().block
    assert np.may_share_memory(prep.feeds["point_features"], block)
    for field in (prep.in_range, prep.points_xyz, prep.batch):
        assert not np.may_share_memory(field, block)


def test_kernels_refuse_short_or_mistyped_buffers() -> None:
    """A buffer shorter than its sizes say, of another item size, read-only where written, or not
    contiguous: a clear error naming it, never a write out of bounds."""
    keys = np.array([5, 3, 5, 9], np.int64)
    out = [np.empty(4, np.int64), np.empty(7, np.int64), np.empty(4, np.int64), np.empty(13, np.int64)]
    assert _preprocess_c.group(keys, 4, 16, *out) == 3 and out[0][:3].tolist() == [3, 5, 9]
    with pytest.raises(ValueError, match="uniq: needs 4 items"):
        _preprocess_c.group(keys, 4, 16, np.empty(3, np.int64), *out[1:])
    with pytest.raises(ValueError, match="keys: needs 4 items of 8 bytes"):
        _preprocess_c.group(keys.astype(np.int32), 4, 16, *out)
    with pytest.raises(ValueError, match="not C-contiguous"):
        _preprocess_c.group(keys[::2], 2, 16, *out)
    frozen = np.empty(4, np.int64)
    frozen.flags.writeable = False
    with pytest.raises(ValueError, match="read-only"):
        _preprocess_c.group(keys, 4, 16, frozen, *out[1:])
    with pytest.raises(ValueError, match="scratch: needs 13 items"):
        _preprocess_c.group(keys, 4, 16, *out[:3], np.empty(12, np.int64))
    with pytest.raises(TypeError, match="takes 7 arguments"):
        _preprocess_c.group(keys, 4, 16)
    table = np.arange(5, dtype=np.int64)
    with pytest.raises(IndexError, match="out of the table's range"):
        preprocess_compiled.gather(table, np.array([0, 4, 5], np.int64))
    with pytest.raises(IndexError, match="out of the table's range"):
        preprocess_compiled.gather(table, np.array([-1], np.int64))
    assert preprocess_compiled.gather(table, np.array([4, 0], np.int64)).tolist() == [4, 0]



def test_pair_kernel_refuses_chunks_that_do_not_fit_the_counts(small_scans: list[np.ndarray],
                                                                monkeypatch: pytest.MonkeyPatch) -> None:
    """``column_pairs`` checks the chunk layout it is given against the counts before it writes a pair:
    the last offset's chunks moved one row back (onto the previous offset's) are an error, never a
    silent overlap or a write out of bounds."""
    chunks = preprocess_compiled._chunks

    def shifted(per_offset, n_pairs, k, pair_chunk_size):
        q, per, ends = chunks(per_offset, n_pairs, k, pair_chunk_size)
        ends = ends.copy()
        ends[-1] -= 1
        return q, per, ends

    monkeypatch.setattr(preprocess_compiled, "_chunks", shifted)
    with pytest.raises(ValueError, match="column_pairs: the chunks or the product table do not fit the counts"):
        preprocess(small_scans[0], SMALL, backend="compiled")
