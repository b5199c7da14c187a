"""Tests of the numpy pre-processing (scan.runtime.preprocess) against brute-force Python oracles.

Every oracle here is written with Python loops, ``math.floor`` and dictionaries keyed by coordinate
tuples; none of them calls the hashing, sorting or table-building code under test. The max pools are
run through ``scan.model.segment_max`` (the model's consumer of the pool tables) so that what is
checked is the value the network sees.

Synthetic points sit at least a tenth of an s-voxel away from every voxel face, so ``math.floor`` in
float64 and the float32 pre-processing can never disagree about which voxel a point falls in.
"""

from __future__ import annotations

import itertools
import math
import re
from collections import Counter, defaultdict
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
import torch

from scan.model import segment_max
from scan.runtime import voxel_hash
from helpers import check_feeds, points_in_cells
from scan.runtime.config import ScanConfig
from scan.runtime.contract import (
    BEV,
    NEIGHBOURS_2D,
    NEIGHBOURS_3D,
    KernelMap,
    PoolTables,
    bev_pool,
    chain_pool,
    kernel_map,
    point_to_voxel,
    points_pool,
    bev_pool_children,
    chain_pool_children,
    input_specs,
    pool_bucket_count,
)
from scan.runtime.preprocess import MAX_PAIR_CHUNK, pair_chunk_size, preprocess, sparse_align

#: A 4.8 x 4.8 x 2.4 m box: grids 24^3 at s, 12^3 at 2s, 6^3 at 4s, BEV 6 x 6.
BOX = ScanConfig(range_min=(0.0, 0.0, 0.0), range_max=(4.8, 4.8, 2.4))

Coord = tuple[int, ...]


# ---------------------------------------------------------------------------------------------
# Synthetic scans and brute-force helpers
# ---------------------------------------------------------------------------------------------
def random_box_scan(rng: np.random.Generator, n: int, extent: tuple[int, int, int] = (12, 12, 12),
                    config: ScanConfig = BOX) -> np.ndarray:
    """``n`` points in random s-cells of the box [0, extent) (s-cell units): float32[n, 4]."""
    cells = rng.integers(0, extent, size=(n, 3))
    return points_in_cells(cells, config, rng)


def scale_cell(p: np.ndarray, config: ScanConfig, scale: int) -> tuple[int, int, int]:
    """The voxel (x, y, z) at ``scale`` times s that contains the point ``p`` (metres), by ``math.floor``."""
    return tuple(math.floor((float(p[a]) - config.range_min[a]) / (config.voxel_size[a] * scale))
                 for a in range(3))  # type: ignore[return-value]


def rows_by_coord(coords: np.ndarray) -> dict[Coord, int]:
    """{coordinate tuple: row} of an int array [M, D], checking the rows are unique."""
    d = {tuple(int(v) for v in row): i for i, row in enumerate(coords)}
    assert len(d) == len(coords), "duplicate voxel rows"
    return d


def pool(feats: np.ndarray, feeds: dict[str, np.ndarray], tables: PoolTables) -> np.ndarray:
    """``segment_max`` of float64 rows over the pool tables ``tables`` of ``feeds``."""
    buckets = [torch.from_numpy(feeds[name]) for name in tables.buckets]
    return segment_max(torch.from_numpy(feats), buckets, torch.from_numpy(feeds[tables.order])).numpy()


def brute_point_max(points: np.ndarray, feats: np.ndarray, config: ScanConfig) -> dict[Coord, np.ndarray]:
    """{(0, x, y, z) s-voxel: max of the ``feats`` rows of its points}, by a loop over the points."""
    best: dict[Coord, np.ndarray] = {}
    for p, f in zip(points, feats):
        key = (0,) + scale_cell(p, config, 1)
        best[key] = np.maximum(best[key], f) if key in best else f
    return best


def decode_kernel_map(feeds: dict[str, np.ndarray], kmap: KernelMap, m: int) -> set[tuple[int, int, int]]:
    """The (output row, offset index, input row) triples that the tables of ``kmap`` encode.

    Product row r is position r % Q of chunk r // Q, whose pairs belong to kernel offset
    ``chunk_offset[r // Q]`` (offset indices here skip the centre); bucket j lists, for each voxel
    with j neighbours (rows after the neighbourless ones, in order), its product rows. Also checks the
    layout the contract promises: one offset's chunks are consecutive, each product row is used at
    most once, and only the end of an offset's last chunk is padding, repeating its last pair.
    """
    pairs, chunk_offset = feeds[kmap.pairs], feeds[kmap.chunk_offset]
    assert pairs.ndim == 2 and chunk_offset.shape == (pairs.shape[0],)
    q = pairs.shape[1]
    centre = kmap.centre
    assert centre not in set(chunk_offset.tolist())
    assert np.all(np.diff(chunk_offset) >= 0), "chunks are grouped by offset, in offset order"
    triples = set()
    used = np.zeros(pairs.size, bool)
    row = m - sum(feeds[name].shape[0] for name in kmap.buckets)
    for name in kmap.buckets:
        for entry in feeds[name]:
            for p in entry:
                kernel = int(chunk_offset[int(p) // q])
                o = kernel - (kernel > centre)
                triples.add((row, o, int(pairs.reshape(-1)[int(p)])))
                assert not used[int(p)], "every product belongs to at most one output voxel"
                used[int(p)] = True
            row += 1
    for kernel in set(chunk_offset.tolist()):
        chunks = np.flatnonzero(chunk_offset == kernel)
        flags = used.reshape(-1, q)[chunks].reshape(-1)
        n_real = int(flags.sum())
        assert n_real > (len(chunks) - 1) * q, "no chunk of padding only"
        assert flags[:n_real].all(), "padding only at the end of an offset's last chunk"
        values = pairs[chunks].reshape(-1)
        assert (values[n_real:] == values[n_real - 1]).all(), "padding repeats the last pair"
    return triples


def brute_kernel_map(coords: np.ndarray, offsets: list[tuple[int, ...]]) -> set[tuple[int, int, int]]:
    """(output row, offset index, input row) for every pair of occupied voxels one offset apart."""
    rows = rows_by_coord(coords)
    triples = set()
    for c, r in rows.items():
        for o, off in enumerate(offsets):
            nb = (c[0],) + tuple(c[1 + a] + off[a] for a in range(len(off))) + c[1 + len(off):]
            if nb in rows:
                triples.add((r, o, rows[nb]))
    return triples


def neighbour_counts(feeds: dict[str, np.ndarray], kmap: KernelMap, m: int) -> np.ndarray:
    """Neighbour count of each voxel row, read off the bucket sizes (rows come sorted by count)."""
    sizes = [feeds[name].shape[0] for name in kmap.buckets]
    return np.repeat(np.arange(len(sizes) + 1), [m - sum(sizes)] + sizes)


#: The lookup paths of the voxel hashing: "dense" (the defaults: one lookup window on these small
#: grids), "slabs" (windows of 2 x-lines plus halo on the main grid of a test, so the lookups run
#: slab by slab with most voxels on a slab boundary), "lines" (one x-line per slab on every grid)
#: and "sorted" (the fallback for grids too large for dense lookup).
LOOKUPS = ["dense", "slabs", "lines", "sorted"]


def use_lookup(lookup: str, monkeypatch: pytest.MonkeyPatch, line: int = 26 * 26) -> None:
    """Select a lookup path of ``LOOKUPS``; ``line``: cells of an x-line of the test's padded grid
    (default: the s-grid of ``BOX``, 26 x 26)."""
    if lookup == "sorted":
        monkeypatch.setattr(voxel_hash, "DENSE_LOOKUP_MAX_CELLS", 0)
    elif lookup == "slabs":
        monkeypatch.setattr(voxel_hash, "SLAB_CELLS", 4 * line)
    elif lookup == "lines":
        monkeypatch.setattr(voxel_hash, "SLAB_CELLS", 1)
    else:
        assert lookup == "dense"


def assert_scratch_restored() -> None:
    """This thread's lookup scratch window is back to all -1."""
    buf = getattr(voxel_hash._scratch, "rows", None)
    assert buf is None or bool((buf == -1).all())


# ---------------------------------------------------------------------------------------------
# sparse_align
# ---------------------------------------------------------------------------------------------
def test_sparse_align_matches_dict() -> None:
    rng = np.random.default_rng(1)
    raw = {(int(rng.integers(0, 2)),) + tuple(int(v) for v in rng.integers(0, 12, 3)) for _ in range(400)}
    coords = np.array(sorted(raw), np.int64)[rng.permutation(len(raw))]
    grid = (6, 6, 6)
    keys, padded = sparse_align(coords, 2, grid)
    assert keys.dtype == np.int64 and keys.shape == (len(coords),)
    assert padded.dims == (8, 8, 8) and padded.cells == 2 * 8**3
    coarse = voxel_hash.key_coords(keys, padded)
    assert [tuple(c) for c in coarse.tolist()] == [(b, x // 2, y // 2, z // 2) for b, x, y, z in coords.tolist()]
    # Keys sort like the coordinates, lexicographically.
    assert np.array_equal(np.argsort(keys, kind="stable"), np.lexsort(coarse.T[::-1]))


# ---------------------------------------------------------------------------------------------
# Voxelisation and max pooling vs dictionaries
# ---------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def box_scan() -> tuple[np.ndarray, object]:
    rng = np.random.default_rng(2)
    block = np.array(list(itertools.product(range(14, 17), repeat=3)))  # a full 3x3x3 block of s-voxels
    pts = np.concatenate([random_box_scan(rng, 1500), random_box_scan(rng, 200, (24, 24, 24)),
                          points_in_cells(block, BOX, rng)])
    return pts, preprocess(pts, BOX)


def test_voxels_per_scale_match_points(box_scan) -> None:
    pts, prep = box_scan
    assert prep.in_range.tolist() == list(range(len(pts)))
    for k, sc in enumerate(BOX.scales):
        expected = {(0,) + scale_cell(p, BOX, sc) for p in pts}
        coords = prep.voxel_coords[k]
        assert set(rows_by_coord(coords)) == expected
        got = coords[prep.feeds[point_to_voxel(k)]]
        assert [tuple(r) for r in got.tolist()] == [(0,) + scale_cell(p, BOX, sc) for p in pts]
    assert np.array_equal(prep.feeds["attn_coords"], prep.voxel_coords[-1][:, 1:].astype(np.float32))


def test_point_features_match_formula(box_scan) -> None:
    pts, prep = box_scan
    f = prep.feeds["point_features"]
    assert f.shape == (len(pts), BOX.point_in_features) and f.dtype == np.float32
    for i in range(0, len(pts), 97):
        p = pts[i].astype(np.float64)
        for a in range(3):
            lo, hi, vs = BOX.range_min[a], BOX.range_max[a], BOX.voxel_size[a]
            assert f[i, a] == pytest.approx((p[a] - (lo + hi) / 2) / ((hi - lo) / 2), abs=1e-6)
            rel = (p[a] - lo) / vs
            assert f[i, 4 + a] == pytest.approx(rel - math.floor(rel) - 0.5, abs=1e-4)
        assert f[i, 3] == pytest.approx(p[3], abs=1e-7)


def test_points_to_voxel_max_pool_matches_dict(box_scan) -> None:
    pts, prep = box_scan
    feats = np.random.default_rng(3).normal(size=(len(pts), 5))
    best = brute_point_max(pts, feats, BOX)
    got = pool(feats, prep.feeds, points_pool(BOX))
    rows = rows_by_coord(prep.voxel_coords[0])
    assert got.shape == (len(rows), 5) and set(rows) == set(best)
    for key, want in best.items():
        assert np.array_equal(got[rows[key]], want)


def test_alignment_2s_to_4s_matches_dict(box_scan) -> None:
    """SA: the 4s voxel's feature is the max over its 2s children."""
    pts, prep = box_scan
    assert BOX.scales == (1, 2, 4)
    children: dict[Coord, set[Coord]] = defaultdict(set)
    for p in pts:
        children[(0,) + scale_cell(p, BOX, 4)].add((0,) + scale_cell(p, BOX, 2))
    c2 = prep.voxel_coords[1]
    feats2 = np.random.default_rng(4).normal(size=(len(c2), 6))
    feat_of = {tuple(c): f for c, f in zip(c2.tolist(), feats2)}
    order4 = sorted(children)  # the oracle's own row order
    want = np.stack([np.max([feat_of[ch] for ch in children[v]], axis=0) for v in order4])

    got = pool(feats2, prep.feeds, chain_pool(BOX, 2))
    rows4 = rows_by_coord(prep.voxel_coords[2])
    e = [rows4[c] for c in order4]
    assert got.shape[0] == len(order4)
    assert np.array_equal(got[e], want)


def test_bev_flattening_matches_dict(box_scan) -> None:
    pts, prep = box_scan
    c4 = prep.voxel_coords[2]
    feats = np.random.default_rng(5).normal(size=(len(c4), 3))
    best: dict[Coord, np.ndarray] = {}
    for (b, x, y, _z), f in zip(c4.tolist(), feats):
        best[(b, x, y)] = np.maximum(best[(b, x, y)], f) if (b, x, y) in best else f
    assert set(rows_by_coord(prep.bev_coords)) == set(best)
    assert set(best) == {(0,) + scale_cell(p, BOX, 4)[:2] for p in pts}
    got = pool(feats, prep.feeds, bev_pool(BOX))
    for row, key in enumerate(prep.bev_coords.tolist()):
        assert np.array_equal(got[row], best[tuple(key)])


def pool_destinations(prep) -> list[tuple[PoolTables, list[int], int, int]]:
    """For every pooling map of BOX: (its tables, destination row of each source row, number of
    destinations, most sources of one destination), by dict."""
    out = [(points_pool(BOX), prep.feeds[point_to_voxel(0)].tolist(), len(prep.voxel_coords[0]),
            BOX.max_points_per_voxel)]
    for k in range(1, len(BOX.scales)):
        f = BOX.scales[k] // BOX.scales[k - 1]
        rows = rows_by_coord(prep.voxel_coords[k])
        out.append((chain_pool(BOX, k),
                    [rows[(b, x // f, y // f, z // f)] for b, x, y, z in prep.voxel_coords[k - 1].tolist()],
                    len(rows), chain_pool_children(BOX, k)))
    rows = rows_by_coord(prep.bev_coords)
    out.append((bev_pool(BOX), [rows[(b, x, y)] for b, x, y, _ in prep.voxel_coords[-1].tolist()], len(rows),
                bev_pool_children(BOX)))
    return out


def test_pool_tables_rows_hold_exactly_one_destination(box_scan) -> None:
    """Each table row lists all sources of one destination, padded only by repeating them."""
    _, prep = box_scan
    padded_rows = 0
    for tables, dest, n_dest, max_children in pool_destinations(prep):
        assert len(tables.buckets) == pool_bucket_count(max_children), tables.prefix
        sources: dict[int, set[int]] = defaultdict(set)
        for s, d in enumerate(dest):
            sources[d].add(s)
        order = prep.feeds[tables.order].tolist()
        assert sorted(order) == list(range(n_dest))
        dest_at = {pos: d for d, pos in enumerate(order)}
        pos = 0
        for b, name in enumerate(tables.buckets):
            table = prep.feeds[name]
            assert table.shape[1] == 2 ** b
            for entry in table.tolist():
                d = dest_at[pos]
                assert {dest[s] for s in entry} == {d}, f"{name}: a row mixes destinations"
                assert set(entry) == sources[d], f"{name}: a row misses sources"
                assert 2 ** (b - 1) < len(sources[d]) <= 2 ** b or (b == 0 and len(sources[d]) == 1)
                padded_rows += len(set(entry)) < len(entry)
                pos += 1
        assert pos == n_dest
    assert padded_rows > 0  # the scan does exercise padding


def test_max_points_per_voxel_caps_to_first_points() -> None:
    """With more points than the cap in one s-voxel, its feature is the max over exactly ``cap`` of them.

    Which ones is documented behaviour of ``pool_tables``: the first ``cap`` points of the voxel in
    input order (the later ones are left out of the max), so only such over-full voxels make the
    result depend on the order of the points.
    """
    cap = 4
    config = BOX.replace(max_points_per_voxel=cap)
    rng = np.random.default_rng(6)
    full = points_in_cells(np.tile([[3, 3, 3]], (10, 1)), config, rng)
    others = points_in_cells(np.array([[0, 0, 0], [0, 0, 0], [7, 1, 2], [7, 1, 2], [7, 1, 2]]), config, rng)
    pts = np.concatenate([others[:2], full[:5], others[2:], full[5:]])
    prep = preprocess(pts, config)
    check_feeds(prep.feeds, config)
    tables = points_pool(config)
    assert [prep.feeds[name].shape[1] for name in tables.buckets] == [1, 2, 4]  # no bucket beyond the cap

    members = [i for i, p in enumerate(pts) if scale_cell(p, config, 1) == (3, 3, 3)]
    assert len(members) == 10
    feats = np.zeros((len(pts), 1))
    feats[members, 0] = np.arange(10.0)  # the largest values sit on the points beyond the cap
    got = pool(feats, prep.feeds, points_pool(config))
    row = rows_by_coord(prep.voxel_coords[0])[(0, 3, 3, 3)]
    entry = prep.feeds[tables.buckets[2]][prep.feeds[tables.order][row] - sum(
        prep.feeds[name].shape[0] for name in tables.buckets[:2])]
    assert sorted(entry.tolist()) == members[:cap]  # exactly 4 distinct points of that voxel
    assert got[row, 0] == max(feats[members[:cap], 0]) == 3.0
    # The voxels under the cap are unaffected.
    assert got[rows_by_coord(prep.voxel_coords[0])[(0, 7, 1, 2)], 0] == 0.0


# ---------------------------------------------------------------------------------------------
# Kernel maps
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("lookup", LOOKUPS)
def test_kernel_maps_match_brute_force(box_scan, lookup: str, monkeypatch: pytest.MonkeyPatch) -> None:
    pts, prep = box_scan
    if lookup != "dense":
        use_lookup(lookup, monkeypatch)
        prep = preprocess(pts, BOX)
    for k in range(len(BOX.scales)):
        coords = prep.voxel_coords[k]
        want = brute_kernel_map(coords, NEIGHBOURS_3D)
        assert decode_kernel_map(prep.feeds, kernel_map(k), len(coords)) == want
        # Rows come sorted by neighbour count, and each bucket holds the voxels of its count.
        per_row = Counter(r for r, _, _ in want)
        want_counts = [per_row[r] for r in range(len(coords))]
        assert want_counts == sorted(want_counts)
        assert neighbour_counts(prep.feeds, kernel_map(k), len(coords)).tolist() == want_counts
        if k == 0:
            assert want_counts[0] == 0 and want_counts[-1] == 26  # both ends are exercised
    bev = prep.bev_coords
    bev4 = np.concatenate([bev, np.zeros((len(bev), 1), np.int64)], axis=1)
    want = brute_kernel_map(bev4, NEIGHBOURS_2D)
    assert decode_kernel_map(prep.feeds, kernel_map(BEV), len(bev)) == want


def test_feeds_follow_the_contract(box_scan) -> None:
    _, prep = box_scan
    check_feeds(prep.feeds, BOX)
    assert list(prep.feeds) == [s.name for s in input_specs(BOX)]
    m = [len(c) for c in prep.voxel_coords]
    n = len(prep.in_range)
    # Every index table is a plain Gather index: non-negative (no -1 sentinel) and below its source size.
    bound = {"pool_pts": n, "pool_bev": m[-1], "conv_bev_pairs": len(prep.bev_coords),
             "conv_bev_chunk_offset": 9, "conv_bev_bucket": prep.feeds["conv_bev_pairs"].size}
    for k in range(len(BOX.scales)):
        if k:
            bound[f"pool_{k}"] = m[k - 1]
        bound[f"conv_{k}_pairs"] = m[k]
        bound[f"conv_{k}_chunk_offset"] = 27
        bound[f"conv_{k}_bucket"] = prep.feeds[f"conv_{k}_pairs"].size
    for name, a in prep.feeds.items():
        assert a.flags["C_CONTIGUOUS"], name
        if a.dtype != np.int64 or a.size == 0:
            continue
        assert a.min() >= 0, name
        if name.startswith("p2v_"):
            assert a.max() < m[int(name[4:])], name
        elif name.endswith("_order"):
            assert sorted(a.tolist()) == list(range(len(a))), name
        else:
            key = name if name.endswith(("_pairs", "_chunk_offset")) else name.rsplit("_", 1)[0]
            assert a.max() < bound[key], name


# ---------------------------------------------------------------------------------------------
# Order invariance, batches
# ---------------------------------------------------------------------------------------------
def test_preprocess_is_invariant_to_point_order() -> None:
    rng = np.random.default_rng(7)
    pts = random_box_scan(rng, 800, (24, 24, 24))
    outside = np.array([[-1.0, 1, 1, 0.5], [1, 1, 2.4, 0.5], [np.nan, 1, 1, 0.5]], np.float32)
    pts = np.concatenate([pts[:300], outside, pts[300:]])
    perm = rng.permutation(len(pts))
    a, b = preprocess(pts, BOX), preprocess(pts[perm], BOX)

    # The voxel order is a function of the voxel set alone, so the voxel tables agree exactly.
    for k in range(len(BOX.scales)):
        assert np.array_equal(a.voxel_coords[k], b.voxel_coords[k])
        for name in kernel_map(k).names:
            assert np.array_equal(a.feeds[name], b.feeds[name]), name
    assert np.array_equal(a.bev_coords, b.bev_coords)

    assert sorted(perm[b.in_range].tolist()) == a.in_range.tolist()
    row_a = {int(i): r for r, i in enumerate(a.in_range)}
    to_a = np.array([row_a[int(perm[i])] for i in b.in_range])
    assert np.array_equal(b.feeds["point_features"], a.feeds["point_features"][to_a])
    for k in range(len(BOX.scales)):
        va = a.voxel_coords[k][a.feeds[point_to_voxel(k)]]
        vb = b.voxel_coords[k][b.feeds[point_to_voxel(k)]]
        assert np.array_equal(vb, va[to_a])


@pytest.mark.parametrize("lookup", LOOKUPS)
def test_batch_of_two_scans_equals_each_alone(lookup: str, monkeypatch: pytest.MonkeyPatch) -> None:
    """Two overlapping scans in one batch: same voxels, neighbours and point maps as alone."""
    use_lookup(lookup, monkeypatch)
    rng = np.random.default_rng(8)
    sa = random_box_scan(rng, 600)
    sb = random_box_scan(rng, 500)
    both = np.concatenate([sa, sb])
    batch = np.repeat([0, 1], [len(sa), len(sb)])
    pab, pa, pb = preprocess(both, BOX, batch=batch), preprocess(sa, BOX), preprocess(sb, BOX)
    check_feeds(pab.feeds, BOX)
    assert pab.batch.tolist() == batch.tolist()

    for k in range(len(BOX.scales)):
        coords = pab.voxel_coords[k]
        counts = neighbour_counts(pab.feeds, kernel_map(k), len(coords))
        got = {tuple(c): n for c, n in zip(coords.tolist(), counts)}
        for b, single in ((0, pa), (1, pb)):
            sc = single.voxel_coords[k]
            sn = neighbour_counts(single.feeds, kernel_map(k), len(sc))
            alone = {(b,) + tuple(c[1:]): n for c, n in zip(sc.tolist(), sn)}
            assert {c: n for c, n in got.items() if c[0] == b} == alone
        # A neighbour never crosses scans (and all same-scan neighbours are there).
        triples = decode_kernel_map(pab.feeds, kernel_map(k), len(coords))
        assert all(coords[r, 0] == coords[s, 0] for r, _, s in triples)
        assert triples == brute_kernel_map(coords, NEIGHBOURS_3D)
        # Per point: the same voxel as when the scan is alone.
        per_point = coords[pab.feeds[point_to_voxel(k)]]
        for b, single, sl in ((0, pa, slice(0, len(sa))), (1, pb, slice(len(sa), None))):
            alone = single.voxel_coords[k][single.feeds[point_to_voxel(k)]]
            assert np.array_equal(per_point[sl, 1:], alone[:, 1:])
            assert np.all(per_point[sl, 0] == b)
    bev_a = {(0,) + tuple(c[1:]) for c in pa.bev_coords.tolist()}
    bev_b = {(1,) + tuple(c[1:]) for c in pb.bev_coords.tolist()}
    assert set(rows_by_coord(pab.bev_coords)) == bev_a | bev_b
    assert np.array_equal(pab.feeds["point_features"], np.concatenate(
        [pa.feeds["point_features"], pb.feeds["point_features"]]))


@pytest.mark.parametrize("lookup", ["dense", "slabs"])
def test_repeated_and_concurrent_calls_agree(lookup: str, monkeypatch: pytest.MonkeyPatch) -> None:
    """The per-thread lookup scratch is restored after each call: reuse and threads change nothing."""
    use_lookup(lookup, monkeypatch)
    rng = np.random.default_rng(11)
    scans = [random_box_scan(rng, n, (24, 24, 24)) for n in (900, 50, 400, 1)]
    first = [preprocess(s, BOX).feeds for s in scans]
    again = [preprocess(s, BOX).feeds for s in scans[::-1]][::-1]

    def in_thread(s: np.ndarray) -> dict[str, np.ndarray]:
        feeds = preprocess(s, BOX).feeds
        assert_scratch_restored()
        return feeds

    with ThreadPoolExecutor(max_workers=4) as pool_:
        threaded = list(pool_.map(in_thread, scans * 2))
    for want, got in zip(first * 3, again + threaded):
        assert all(np.array_equal(want[n], got[n]) for n in want)
    assert_scratch_restored()


def test_lookup_slabs_change_no_output(monkeypatch: pytest.MonkeyPatch) -> None:
    """Slab-by-slab lookups give exactly the feeds of one whole-grid window, for a batch too."""
    rng = np.random.default_rng(14)
    sa, sb = random_box_scan(rng, 1500, (24, 24, 24)), random_box_scan(rng, 700)
    both = np.concatenate([sa, sb])
    batch = np.repeat([0, 2], [len(sa), len(sb)])  # scan 1 empty: a run of empty slabs
    perm = rng.permutation(len(both))  # points (so keys) in no particular order
    want = preprocess(both[perm], BOX, batch=batch[perm])
    for cells in (4 * 26 * 26, 3 * 26 * 26, 1000, 1):
        monkeypatch.setattr(voxel_hash, "SLAB_CELLS", cells)
        got = preprocess(both[perm], BOX, batch=batch[perm])
        assert list(got.feeds) == list(want.feeds)
        for name in want.feeds:
            assert got.feeds[name].dtype == want.feeds[name].dtype, name
            assert np.array_equal(got.feeds[name], want.feeds[name]), (cells, name)
        assert all(np.array_equal(g, w) for g, w in zip(got.voxel_coords, want.voxel_coords))
        assert np.array_equal(got.bev_coords, want.bev_coords)
        assert_scratch_restored()


def test_scratch_is_one_window_on_the_paper_grid() -> None:
    """On the paper's grids a thread keeps at most ``SLAB_CELLS`` cells of each scratch, not the grid."""
    cfg = ScanConfig.paper()
    rng = np.random.default_rng(15)
    pts = rng.uniform(-40, 40, (3000, 4)).astype(np.float32)
    pts[:, 2] = rng.uniform(-2.5, 1.0, len(pts))
    pts[:, 3] = 0.5

    def run() -> dict[str, int]:  # the numpy path's lookup windows (the compiled path has none)
        preprocess(pts, cfg, backend="numpy")
        preprocess(np.concatenate([pts, pts]), cfg, batch=np.repeat([0, 1], len(pts)), backend="numpy")
        assert_scratch_restored()
        return {"rows": voxel_hash._scratch.rows.shape[0]}

    with ThreadPoolExecutor(max_workers=1) as pool_:  # a fresh thread: fresh scratch
        sizes = pool_.submit(run).result()
    g = cfg.grid_shape(1)
    assert (g[0] + 2) * (g[1] + 2) * (g[2] + 2) > 8 * voxel_hash.SLAB_CELLS
    assert all(0 < n <= voxel_hash.SLAB_CELLS for n in sizes.values()), sizes


# ---------------------------------------------------------------------------------------------
# Edge cases
# ---------------------------------------------------------------------------------------------
def test_crop_drops_out_of_range_and_non_finite_points() -> None:
    cfg = ScanConfig.paper()
    pts = np.array([
        [0, 0, 0, 0.5],            # kept
        [-48, -48, -3, 0.0],       # kept: the lower bound is inside
        [48, 0, 0, 0.5],           # dropped: the upper bound is outside
        [0, 47.99, 1.49, 1.0],     # kept
        [0, 0, 1.5, 0.5],          # dropped (z upper bound)
        [0, -48.01, 0, 0.5],       # dropped
        [np.nan, 0, 0, 0.5],       # dropped
        [0, np.inf, 0, 0.5],       # dropped
        [0, 0, 0, np.nan],         # dropped: non-finite intensity
        [0, 0, -np.inf, 0.5],      # dropped
        [10, -20, -2.9, 2.0],      # kept (intensity is clipped, not a reason to drop)
    ], np.float32)
    prep = preprocess(pts, cfg)
    want = [i for i, p in enumerate(pts.tolist())
            if all(math.isfinite(v) for v in p[:4])
            and all(cfg.range_min[a] <= p[a] < cfg.range_max[a] for a in range(3))]
    assert want == [0, 1, 3, 10]
    assert prep.in_range.tolist() == want and prep.in_range.dtype == np.int64
    assert np.array_equal(prep.points_xyz, pts[want, :3])
    assert prep.feeds["point_features"][:, 3].tolist() == [0.5, 0.0, 1.0, 1.0]
    assert prep.voxel_coords[0].min() >= 0
    assert np.all(prep.voxel_coords[0][:, 1:] < np.asarray(cfg.grid_shape(1)))


@pytest.mark.parametrize("pts", [
    np.zeros((0, 4), np.float32),
    np.array([[60, 0, 0, 0.5], [0, 0, -5, 0.5], [np.nan, np.nan, np.nan, np.nan]], np.float32),
], ids=["empty", "all-outside"])
def test_empty_feeds_are_valid(pts: np.ndarray) -> None:
    cfg = ScanConfig.paper()
    prep = preprocess(pts, cfg)
    check_feeds(prep.feeds, cfg)
    for spec in input_specs(cfg):
        assert prep.feeds[spec.name].shape[0] == 0, spec.name
    assert prep.in_range.shape == (0,) and prep.points_xyz.shape == (0, 3)
    assert [c.shape for c in prep.voxel_coords] == [(0, 4)] * 3 and prep.bev_coords.shape == (0, 3)


def test_one_point_scan() -> None:
    cfg = ScanConfig.paper()
    pts = np.array([[1.05, -2.05, 0.05, 0.3]], np.float32)
    prep = preprocess(pts, cfg)
    check_feeds(prep.feeds, cfg)
    for k, sc in enumerate(cfg.scales):
        assert prep.voxel_coords[k].tolist() == [[0, *scale_cell(pts[0], cfg, sc)]]
        assert prep.feeds[point_to_voxel(k)].tolist() == [0]
        kmap = kernel_map(k)
        assert prep.feeds[kmap.pairs].size == 0 and prep.feeds[kmap.chunk_offset].size == 0
        assert [prep.feeds[name].shape for name in kmap.buckets] == [(0, j) for j in range(1, 27)]
    pts_pool = points_pool(cfg)
    assert prep.feeds[pts_pool.buckets[0]].tolist() == [[0]] and prep.feeds[pts_pool.order].tolist() == [0]
    assert prep.bev_coords.tolist() == [[0, *scale_cell(pts[0], cfg, 4)[:2]]]
    assert prep.feeds["attn_coords"].tolist() == [list(map(float, scale_cell(pts[0], cfg, 4)))]


def test_extra_columns_are_ignored() -> None:
    rng = np.random.default_rng(9)
    pts = random_box_scan(rng, 300)
    ring = np.concatenate([pts, rng.integers(0, 32, (len(pts), 1)).astype(np.float32)], axis=1)
    a, b = preprocess(pts, BOX), preprocess(ring, BOX)
    assert all(np.array_equal(a.feeds[n], b.feeds[n]) for n in a.feeds)


@pytest.mark.parametrize("shape", [(10, 3), (8,), (2, 3, 4), (0, 2)])
def test_bad_point_shapes_raise(shape: tuple[int, ...]) -> None:
    with pytest.raises(ValueError, match=r"points: .*" + re.escape(str(list(shape)))):
        preprocess(np.zeros(shape, np.float32), ScanConfig.small())


def test_bad_dtype_and_batch_raise() -> None:
    with pytest.raises(ValueError, match="dtype"):
        preprocess(np.full((3, 4), "a"), ScanConfig.small())
    pts = np.zeros((5, 4), np.float32)
    with pytest.raises(ValueError, match=r"batch: expected shape \[5\] .*got \[4\]"):
        preprocess(pts, ScanConfig.small(), batch=np.zeros(4, np.int64))
    with pytest.raises(ValueError, match="batch: scan indices must be non-negative, got -1"):
        preprocess(pts, ScanConfig.small(), batch=np.array([0, 0, -1, 0, 0]))
    with pytest.raises(ValueError, match="batch: expected an integer array, got dtype float64"):
        preprocess(pts, ScanConfig.small(), batch=np.zeros(5))


# ---------------------------------------------------------------------------------------------
# The real sample (slow: a full SemanticKITTI scan)
# ---------------------------------------------------------------------------------------------
@pytest.mark.slow
def test_real_scan_kernel_maps_and_pools(real_scan: np.ndarray) -> None:
    """The real SemanticKITTI sample (conftest's ``real_scan``, skipped when absent)."""
    pts = real_scan
    cfg = ScanConfig.paper()
    prep = preprocess(pts, cfg)
    check_feeds(prep.feeds, cfg)
    for k in range(len(cfg.scales)):
        coords = prep.voxel_coords[k]
        assert decode_kernel_map(prep.feeds, kernel_map(k), len(coords)) == \
            brute_kernel_map(coords, NEIGHBOURS_3D)
    kept = pts[prep.in_range]
    for k, sc in enumerate(cfg.scales):
        per_point = [(0,) + scale_cell(p, cfg, sc) for p in kept]
        assert set(rows_by_coord(prep.voxel_coords[k])) == set(per_point)
        assert [tuple(c) for c in prep.voxel_coords[k][prep.feeds[point_to_voxel(k)]].tolist()] == per_point
    feats = np.random.default_rng(10).normal(size=(len(kept), 2))
    best = brute_point_max(kept, feats, cfg)
    got = pool(feats, prep.feeds, points_pool(cfg))
    for row, c in enumerate(prep.voxel_coords[0].tolist()):
        assert np.array_equal(got[row], best[tuple(c)])



def test_intensity_unit_maps_raw_sensor_values() -> None:
    """nuScenes models carry intensity_unit = 1/255, so raw 0..255 intensities reach the net in [0, 1]."""
    from scan.runtime.preprocess import point_features

    xyz = np.zeros((3, 3), np.float32)
    raw = np.array([255.0, 51.0, 300.0], np.float32)
    kitti = point_features(xyz, raw / 255.0, ScanConfig())
    nus = point_features(xyz, raw, ScanConfig(intensity_unit=1 / 255))
    np.testing.assert_allclose(nus[:, 3], [1.0, 0.2, 1.0], rtol=1e-6)  # clipped above 1
    np.testing.assert_allclose(nus[:, 3], np.clip(kitti[:, 3], 0, 1), rtol=1e-6)
    with pytest.raises(ValueError, match="intensity_unit"):
        ScanConfig(intensity_unit=0.0)


def test_pair_chunk_size_bounds() -> None:
    for total in (0, 1, 15, 16 * 26 * 4, 10**5, 209_028, 10**8):
        q = pair_chunk_size(total, 26)
        assert q & (q - 1) == 0 and 16 <= q <= MAX_PAIR_CHUNK, (total, q)
        if 16 * 4 * 26 <= total <= MAX_PAIR_CHUNK * 4 * 26:
            assert total // (8 * 26) < q <= total // (4 * 26)  # about a quarter of the mean per offset



# ---------------------------------------------------------------------------------------------
# Voxel hashing helpers, on the dense lookup grid and on its sorted fallback
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("cells", [2**12, 2**40, 2**62])  # int32 packed sort, int64, stable argsort
def test_group_keys_match_dict(cells: int) -> None:
    rng = np.random.default_rng(12)
    keys = rng.integers(0, 300, 2000) * (cells // 300)
    groups = voxel_hash.group_keys(keys, cells)
    members: dict[int, list[int]] = defaultdict(list)
    for i, k in enumerate(keys.tolist()):
        members[k].append(i)
    assert groups.keys.tolist() == sorted(members)
    assert groups.runs.tolist() == [len(members[k]) for k in sorted(members)]
    assert groups.sources.tolist() == [i for k in sorted(members) for i in members[k]]
    assert all(a.dtype == np.int64 for a in (groups.keys, groups.sources, groups.runs))
    empty = voxel_hash.group_keys(keys[:0], cells)
    assert all(a.shape == (0,) for a in (empty.keys, empty.sources, empty.runs))


@pytest.mark.parametrize("lookup", LOOKUPS)
@pytest.mark.parametrize("kind", ["3d", "2d", "partial"])
def test_neighbour_table_matches_dict(kind: str, lookup: str, monkeypatch: pytest.MonkeyPatch) -> None:
    use_lookup(lookup, monkeypatch, line=9 * 7)
    offsets = {"3d": NEIGHBOURS_3D, "2d": NEIGHBOURS_2D,
               "partial": [(1, 0, 0), (0, -1, 1), (-1, -1, -1), (0, 0, 1)]}[kind]
    grid = (6, 7, 1) if kind == "2d" else (6, 7, 5)
    rng = np.random.default_rng(13)
    raw = {(int(rng.integers(0, 2)),) + tuple(int(v) for v in rng.integers(0, grid)) for _ in range(300)}
    coords = np.array(sorted(raw), np.int64)  # sorted like their keys
    keys, padded = voxel_hash.coord_keys(coords, grid)
    assert np.all(np.diff(keys) > 0)
    if lookup in ("slabs", "lines"):
        assert len(voxel_hash._slabs(keys, padded)[1]) > 2  # several slabs with voxels
    row_of = {c: i for i, c in enumerate(map(tuple, coords.tolist()))}
    want = [[row_of.get((b, x + o[0], y + o[1], z + (o[2] if len(o) == 3 else 0)), -1) for o in offsets]
            for b, x, y, z in coords.tolist()]
    table = voxel_hash.neighbour_table(keys, padded, offsets)
    assert table.dtype == np.int32 and table.tolist() == want
    assert (table >= 0).sum(axis=1).max() > len(offsets) // 2  # dense enough to exercise the lookups
    assert voxel_hash.neighbour_table(keys[:0], padded, offsets).shape == (0, len(offsets))
    assert_scratch_restored()


def test_neighbour_table_rejects_offsets_beyond_one_cell() -> None:
    keys, padded = voxel_hash.coord_keys(np.array([[0, 1, 1, 1], [0, 1, 1, 3]], np.int64), (4, 4, 4))
    with pytest.raises(ValueError, match="offset"):
        voxel_hash.neighbour_table(keys, padded, [(0, 0, 2)])


@pytest.mark.parametrize("lookup", ["dense", "slabs"])
def test_scratch_is_restored_after_an_error(lookup: str, monkeypatch: pytest.MonkeyPatch) -> None:
    """An exception in the middle of the dense lookups (a Ctrl-C, say) leaves the per-thread scratch restored."""
    use_lookup(lookup, monkeypatch, line=9 * 7)
    grid = (6, 7, 5)
    rng = np.random.default_rng(16)
    coords = np.unique(np.concatenate([rng.integers(0, 2, (200, 1)), rng.integers(0, grid, (200, 3))], axis=1),
                       axis=0)
    keys, padded = voxel_hash.coord_keys(coords, grid)
    want = voxel_hash.neighbour_table(keys, padded, NEIGHBOURS_3D)

    class Interrupted(Exception):
        pass

    class FailingTake:
        """numpy, whose ``take`` raises on its second call."""

        calls = 0

        def __getattr__(self, name: str):
            return getattr(np, name)

        def take(self, *args, **kwargs):
            FailingTake.calls += 1
            if FailingTake.calls == 2:
                raise Interrupted
            return np.take(*args, **kwargs)

    monkeypatch.setattr(voxel_hash, "_LOOKUP_BLOCK", 16)
    monkeypatch.setattr(voxel_hash, "np", FailingTake())
    with pytest.raises(Interrupted):
        voxel_hash.neighbour_table(keys, padded, NEIGHBOURS_3D)
    monkeypatch.undo()
    assert_scratch_restored()
    assert np.array_equal(voxel_hash.neighbour_table(keys, padded, NEIGHBOURS_3D), want)  # still usable
