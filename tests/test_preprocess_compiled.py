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
from scan.runtime.contract import kernel_map, points_pool  # noqa: E402
from scan.runtime.preprocess import Prepared, build_grid, preprocess, resolve_backend, sparse_align  # noqa: E402
from scan.runtime.voxel_hash import coord_keys, padded_grid  # noqa: E402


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


def check_grid(keys: np.ndarray, padded, *, coords: np.ndarray | None = None, factor: int = 0) -> None:
    """One s-grid (kernel map 0, the points' pooling) of ``keys`` int64[S] on ``padded``: the
    compiled ``build_grid`` (from ``coords`` int64[S, 4] floored by ``factor`` where given) gives
    numpy's coordinates, source rows and feeds, bit for bit."""
    kmap, pool = kernel_map(0), points_pool(SMALL)
    want = build_grid(keys, padded, kmap, pool)
    preprocess_compiled.begin_scan()
    source = keys if coords is None else coords
    got_coords, got_rows, got_feeds, _ = preprocess_compiled.build_grid(source, padded, kmap, pool, factor=factor)
    assert got_coords.tobytes() == want.coords.tobytes() and got_rows.tobytes() == want.source_rows.tobytes()
    assert list(got_feeds) == [kmap.pairs, kmap.chunk_offset, *kmap.buckets, *pool.buckets, pool.order]
    for name, w in want.feeds.items():
        g = got_feeds[name]
        assert (g.dtype, g.shape) == (w.dtype, w.shape) and g.tobytes() == w.tobytes(), name


def test_grouping_matches_numpy_with_duplicates_and_wide_keys(lookup: str) -> None:
    """The radix sort groups like ``group_keys`` (sources by key, in index order within a key):
    many duplicates, runs of equal consecutive keys (1 to 9, as consecutive points of a scan in one
    voxel), one voxel, and keys too wide to pack with their source index (scans of a batch up to
    2**50: the sort through the run indices)."""
    rng = np.random.default_rng(2)
    grid = (12, 10, 8)
    for scans, n in ((1, 1), (1, 50), (3, 5000), (2**50, 3000)):
        coords = np.stack([rng.integers(0, scans, n), *(rng.integers(0, g, n) for g in grid)], axis=1)
        coords[: n // 3] = coords[n // 3: 2 * (n // 3)]  # many duplicates
        coords = np.repeat(coords, rng.integers(1, 10, n), axis=0)  # runs of equal keys
        keys, padded = coord_keys(coords, grid)
        assert (padded.cells.bit_length() + len(keys).bit_length() > 62) == (scans > 2**30)
        check_grid(keys, padded)
    check_grid(np.full(17, coord_keys(np.array([[0, 3, 4, 5]]), grid)[0][0]), padded_grid(grid, 1))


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


def test_coarse_keys_match_numpy() -> None:
    """Coarse keys by a shift (factors that are powers of two) and by division (others)."""
    rng = np.random.default_rng(8)
    coords = np.concatenate([rng.integers(0, 3, (500, 1)), rng.integers(0, 40, (500, 3))], axis=1)
    coords[:3, 1:] = 0
    for factor in (1, 2, 3, 4, 5):
        grid = tuple(int(g) for g in -(-np.array([40, 40, 40]) // factor))
        keys, padded = sparse_align(coords, factor, grid)
        check_grid(keys, padded, coords=coords, factor=factor)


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


def test_grid_entries_refuse_bad_buffers_and_plans() -> None:
    """A buffer shorter than its sizes say, of another item size, read-only where written, or not
    contiguous, inconsistent kernel parameters, buffers that no earlier step wrote, and rows of the
    finer grid out of range: a clear error naming it, never a write out of bounds."""
    kmap, pool = kernel_map(0), points_pool(SMALL)
    keys, padded = coord_keys(np.array([[0, 1, 1, 1], [0, 1, 1, 2], [0, 3, 2, 1]]), (8, 8, 8))
    spec = preprocess_compiled._spec(kmap, pool, padded.dims, 0, False)
    params, dims = spec.params, spec.dims
    buckets, big = len(pool.buckets), preprocess_compiled.MAX_COLUMN_VOXELS
    groups_bytes, sort_bytes = _preprocess_c.grid_scratch(3, 0)
    layout = np.empty(1 + 3 * (2 + len(kmap.buckets) + buckets + 4), np.int64)

    def group(k=keys, groups=None, sort=None, par=params, factor=0):
        groups = np.empty(groups_bytes, np.uint8) if groups is None else groups
        sort = np.empty(sort_bytes, np.uint8) if sort is None else sort
        work = _preprocess_c.grid_group(k, 3, factor, 0, dims, padded.cells, par, buckets, big, groups, sort)
        return groups, np.empty(work, np.uint8)

    with pytest.raises(ValueError, match="sources: needs 3 items of 8 bytes"):
        group(k=keys.astype(np.int32))
    with pytest.raises(ValueError, match="sources: needs 12 items"):
        group(factor=2)  # coordinates: four per source
    with pytest.raises(ValueError, match="groups: needs"):
        group(groups=np.empty(groups_bytes - 1, np.uint8))
    with pytest.raises(ValueError, match="sort: needs"):
        group(sort=np.empty(sort_bytes - 1, np.uint8))
    with pytest.raises(ValueError, match="not C-contiguous"):
        group(k=np.repeat(keys, 2)[::2])
    frozen = np.empty(groups_bytes, np.uint8)
    frozen.flags.writeable = False
    with pytest.raises(ValueError, match="read-only"):
        group(groups=frozen)
    bad = params.copy()
    bad[0] = 33  # more offsets than the masks hold
    with pytest.raises(ValueError, match="parameters are inconsistent"):
        group(par=bad)
    with pytest.raises(TypeError, match="takes 11 arguments"):
        _preprocess_c.grid_group(keys, 3)
    groups, work = group()
    out = np.empty(1 << 16, np.uint8)
    with pytest.raises(ValueError, match="groups were not planned"):
        _preprocess_c.grid_fill(groups, work, params, out, None)
    with pytest.raises(ValueError, match="groups were not written by grid_group"):
        _preprocess_c.grid_plan(np.zeros(groups_bytes, np.uint8), params, 0, work, layout)
    with pytest.raises(ValueError, match="work: needs"):
        _preprocess_c.grid_plan(groups, params, 0, work[:-1], layout)
    with pytest.raises(ValueError, match="layout: needs"):
        _preprocess_c.grid_plan(groups, params, 0, work, layout[:-1])
    with pytest.raises(ValueError, match="parameters are inconsistent"):  # not the ones it was grouped with
        bev = preprocess_compiled._spec(kernel_map("bev"), pool, padded.dims, 0, False)
        _preprocess_c.grid_plan(groups, bev.params, 0, work, layout)
    _preprocess_c.grid_plan(groups, params, 2, work, layout)
    with pytest.raises(ValueError, match="out: needs"):
        _preprocess_c.grid_fill(groups, work, params, np.empty(int(layout[0]) - 1, np.uint8), None)
    out = np.empty(int(layout[0]), np.uint8)
    with pytest.raises(ValueError, match="no finer_rows were given"):
        _preprocess_c.grid_fill(groups, work, params, out, None)
    with pytest.raises(IndexError, match="out of this grid's sources"):
        _preprocess_c.grid_fill(groups, work, params, out, np.array([0, 3], np.int64))
    _preprocess_c.grid_fill(groups, work, params, out, np.array([2, 0], np.int64))
    p2v = np.ndarray((2,), np.int64, out, int(layout[-3]))
    source_rows = np.ndarray((3,), np.int64, out, int(layout[-6]))
    assert p2v.tolist() == [source_rows[2], source_rows[0]]
