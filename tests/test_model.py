"""Tests of the torch SCAN model (scan.model) against independent oracles.

- The submanifold convolution against torch's dense ``conv3d`` / ``conv2d`` on the densified grid.
- The position encoding against the paper's formula evaluated with ``math.sin`` / ``math.cos``.
- FAVOR+ against exact softmax attention, with a growing number of random features.
- Whole-model properties: invariance to the order of the points, gradients reaching every
  parameter, training-only outputs, empty and one-point scans, the paper config's size.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from scan.model import (
    FavorCrossAttention,
    ScanModel,
    SubMConv,
    graph_form,
    linear_attention,
    orthogonal_gaussian,
    parameter_count,
    position_encoding,
    softmax_kernel,
)
from helpers import check_feeds, feeds_to_torch, points_in_cells
from scan.runtime.config import ScanConfig
from scan.runtime.contract import BEV, OFFSETS_2D, OFFSETS_3D, KernelMap, input_specs, kernel_map
from scan.runtime.preprocess import preprocess

#: A 4.8 x 4.8 x 2.4 m box: grids 24^3 at s, 12^3 at 2s, 6^3 at 4s, BEV 6 x 6.
BOX = ScanConfig(range_min=(0.0, 0.0, 0.0), range_max=(4.8, 4.8, 2.4))
#: The small network on that box.
SMALL_BOX = ScanConfig.small().replace(range_min=BOX.range_min, range_max=BOX.range_max)
#: Outputs in training mode (heads only) and in eval mode (also contract v3's argmax and probability).
TRAIN_OUTPUTS = {"semantic_logits", "offsets", "heatmap"}
OUTPUTS = TRAIN_OUTPUTS | {"semantic_argmax", "semantic_probability"}


@pytest.fixture(autouse=True, scope="module")
def _one_torch_thread():
    """Run this module's small tensors on one intra-op thread, restoring the setting afterwards.

    On a loaded 2-core machine torch's two spinning pool threads made these tests 2-8x slower.
    """
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


# ---------------------------------------------------------------------------------------------
# Synthetic scans
# ---------------------------------------------------------------------------------------------
def conv_scene(rng: np.random.Generator, n_random: int = 400) -> np.ndarray:
    """A scan of the BOX with, at every scale, voxels of 0 and of all 26 neighbours.

    Random points fill s-cells [0, 12)^3; at each scale sc in (1, 2, 4) a full 3 x 3 x 3 block of
    sc-voxels sits at the origin (so its centre has all 26 neighbours, and the BEV centre all 8);
    one point in the far 4s voxel (5, 5, 5) has no neighbour at any scale.
    """
    parts = [rng.integers(0, 12, size=(n_random, 3))]
    for sc in (1, 2, 4):
        block = np.array(list(itertools.product(range(3), repeat=3)))
        parts.append(block * sc + rng.integers(0, sc, size=block.shape))
    parts.append(np.array([[21, 22, 23]]))
    return points_in_cells(np.concatenate(parts), BOX, rng)


def dense_scene(rng: np.random.Generator, n_dense: int = 2500, n_scattered: int = 600) -> np.ndarray:
    """A scan of the default range: a dense 2.4 x 2.4 x 1.2 m box (3^3 voxels at 4s) and scattered points."""
    config = ScanConfig()
    box = rng.integers(0, 12, size=(n_dense, 3)) + np.array([240, 240, 20])  # x, y from 0 m, z from -1 m
    lo, hi = np.zeros(3, np.int64), np.asarray(config.grid_shape(1))
    scattered = rng.integers(lo, hi, size=(n_scattered, 3))
    return points_in_cells(np.concatenate([box, scattered]), config, rng)


def conv_maps(feeds: dict[str, torch.Tensor], kmap: KernelMap) -> tuple:
    """The arguments of ``SubMConv`` for the grid of ``kmap``: pairs, chunk offsets, buckets."""
    return feeds[kmap.pairs], feeds[kmap.chunk_offset], [feeds[name] for name in kmap.buckets]


# ---------------------------------------------------------------------------------------------
# Submanifold convolution vs dense convolution
# ---------------------------------------------------------------------------------------------
def dense_kernel(conv: SubMConv, offsets: tuple[tuple[int, ...], ...]) -> torch.Tensor:
    """The dense conv weight [Cout, Cin, 3, ...] equal to ``conv``: offset d's [Cin, Cout] goes to tap d + 1."""
    k, cin, cout = conv.weight.shape
    w = torch.zeros((cout, cin) + (3,) * len(offsets[0]), dtype=conv.weight.dtype)
    for i, off in enumerate(offsets):
        w[(slice(None), slice(None)) + tuple(d + 1 for d in off)] = conv.weight[i].T
    return w


def random_conv(cin: int, cout: int, dims: int, seed: int) -> SubMConv:
    torch.manual_seed(seed)
    conv = SubMConv(cin, cout, dims=dims).double()
    with torch.no_grad():
        conv.weight.normal_()
    return conv


def densify(coords: np.ndarray, feats: torch.Tensor, grid: tuple[int, ...], batches: int) -> torch.Tensor:
    """[batches, C, *grid] with ``feats`` [M, C] at (batch, *site) ``coords`` and zeros elsewhere."""
    dense = torch.zeros((batches, feats.shape[1]) + tuple(grid), dtype=feats.dtype)
    idx = tuple(torch.from_numpy(coords[:, a]) for a in range(coords.shape[1]))
    dense[(idx[0], slice(None), *idx[1:])] = feats  # a starred index is Python 3.11+
    return dense


def read_sites(dense: torch.Tensor, coords: np.ndarray) -> torch.Tensor:
    idx = tuple(torch.from_numpy(coords[:, a]) for a in range(coords.shape[1]))
    return dense[(idx[0], slice(None), *idx[1:])]


@pytest.fixture(scope="module")
def conv_prep():
    return preprocess(conv_scene(np.random.default_rng(0)), BOX)


def test_dense_kernel_layout_is_a_permute() -> None:
    """The contract's note: dense weight = weight.permute(2, 1, 0).reshape(Cout, Cin, 3, 3, 3)."""
    conv = random_conv(3, 5, 3, seed=1)
    assert torch.equal(dense_kernel(conv, OFFSETS_3D), conv.weight.permute(2, 1, 0).reshape(5, 3, 3, 3, 3))


@pytest.mark.parametrize("k", [0, 1, 2])
def test_submanifold_conv3d_equals_dense_conv3d(conv_prep, k: int) -> None:
    prep = conv_prep
    feeds = feeds_to_torch(prep.feeds)
    coords = prep.voxel_coords[k]
    sizes = [feeds[name].shape[0] for name in kernel_map(k).buckets]
    assert len(coords) - sum(sizes) > 0 and sizes[-1] > 0  # voxels with 0 and with 26 neighbours
    x = torch.from_numpy(np.random.default_rng(10 + k).normal(size=(len(coords), 3)))
    conv = random_conv(3, 4, 3, seed=k)
    got = conv(x, *conv_maps(feeds, kernel_map(k)))

    grid = BOX.grid_shape(BOX.scales[k])
    dense = F.conv3d(densify(coords, x, grid, 1), dense_kernel(conv, OFFSETS_3D), padding=1)
    want = read_sites(dense, coords)
    torch.testing.assert_close(got, want, rtol=1e-10, atol=1e-10)
    # The exported form (one batched MatMul over all chunks) computes the same convolution.
    with graph_form(conv):
        assert conv.batched_products
        traced = conv(x, *conv_maps(feeds, kernel_map(k)))
    assert not conv.batched_products
    torch.testing.assert_close(traced, want, rtol=1e-10, atol=1e-10)


def test_submanifold_conv2d_equals_dense_conv2d(conv_prep) -> None:
    prep = conv_prep
    feeds = feeds_to_torch(prep.feeds)
    coords = prep.bev_coords
    sizes = [feeds[name].shape[0] for name in kernel_map(BEV).buckets]
    assert len(coords) - sum(sizes) > 0 and sizes[-1] > 0  # cells with 0 and with 8 neighbours
    x = torch.from_numpy(np.random.default_rng(20).normal(size=(len(coords), 4)))
    conv = random_conv(4, 3, 2, seed=20)
    got = conv(x, *conv_maps(feeds, kernel_map(BEV)))
    dense = F.conv2d(densify(coords, x, BOX.bev_shape, 1), dense_kernel(conv, OFFSETS_2D), padding=1)
    torch.testing.assert_close(got, read_sites(dense, coords), rtol=1e-10, atol=1e-10)


def test_submanifold_conv_on_a_batch_equals_batched_dense_conv() -> None:
    """Two overlapping scans in one batch: the dense oracle convolves each batch item separately."""
    rng = np.random.default_rng(30)
    a, b = conv_scene(rng, 300), conv_scene(rng, 300)
    prep = preprocess(np.concatenate([a, b]), BOX, batch=np.repeat([0, 1], [len(a), len(b)]))
    feeds = feeds_to_torch(prep.feeds)
    for k in range(len(BOX.scales)):
        coords = prep.voxel_coords[k]
        x = torch.from_numpy(rng.normal(size=(len(coords), 2)))
        conv = random_conv(2, 3, 3, seed=30 + k)
        got = conv(x, *conv_maps(feeds, kernel_map(k)))
        dense = F.conv3d(densify(coords, x, BOX.grid_shape(BOX.scales[k]), 2), dense_kernel(conv, OFFSETS_3D),
                         padding=1)
        torch.testing.assert_close(got, read_sites(dense, coords), rtol=1e-10, atol=1e-10)


# ---------------------------------------------------------------------------------------------
# Position encoding
# ---------------------------------------------------------------------------------------------
def pe_oracle(coord: tuple[float, float, float], channels: int) -> list[float]:
    """The paper's PE_2i = sin(p / 10000^(2i/d)), PE_2i+1 = cos(…), d = channels / 3, per axis block.

    Block sizes per the function's docstring: x and y take 2 * round(channels / 6) channels, z the rest.
    """
    d = channels / 3
    nxy = 2 * round(channels / 6)
    out = []
    for axis, n in enumerate((nxy, nxy, channels - 2 * nxy)):
        for ch in range(n):
            i = ch // 2
            angle = coord[axis] / 10000 ** (2 * i / d)
            out.append(math.sin(angle) if ch % 2 == 0 else math.cos(angle))
    return out


@pytest.mark.parametrize("channels", [64, 32, 48])
def test_position_encoding_matches_formula(channels: int) -> None:
    coords = [(0.0, 0.0, 0.0), (1.0, 2.0, 3.0), (119.0, 57.0, 11.0), (5.0, 100.0, 2.0)]
    got = position_encoding(torch.tensor(coords, dtype=torch.float32), channels)
    assert got.shape == (len(coords), channels) and got.dtype == torch.float32
    want = torch.tensor([pe_oracle(c, channels) for c in coords], dtype=torch.float32)
    torch.testing.assert_close(got, want, rtol=0, atol=3e-5)


def test_position_encoding_channel_split_for_the_paper() -> None:
    """C = 64: x in channels 0..21, y in 22..43, z in 44..63 (origin: sin 0 = 0, cos 0 = 1)."""
    pe = position_encoding(torch.tensor([[0.0, 0.0, 7.0], [3.0, 0.0, 0.0]]), 64)
    assert pe[0, :44].tolist() == [0.0, 1.0] * 22
    assert pe[0, 44] == pytest.approx(math.sin(7.0), abs=1e-6)
    assert pe[1, 0] == pytest.approx(math.sin(3.0), abs=1e-6) and pe[1, 22:].tolist() == [0.0, 1.0] * 21
    assert position_encoding(torch.zeros(0, 3), 64).shape == (0, 64)


# ---------------------------------------------------------------------------------------------
# FAVOR+
# ---------------------------------------------------------------------------------------------
def test_orthogonal_gaussian_blocks_are_orthogonal() -> None:
    g = torch.Generator().manual_seed(0)
    w = orthogonal_gaussian(40, 16, g).double()
    assert w.shape == (40, 16)
    for start in (0, 16, 32):
        block = w[start:start + 16]
        unit = block / block.norm(dim=1, keepdim=True)
        torch.testing.assert_close(unit @ unit.T, torch.eye(len(block), dtype=torch.float64), atol=1e-5, rtol=0)
    # Rows of different blocks are independent draws, not orthogonal.
    assert (w[0] @ w[16]).abs() > 1e-3 or (w[1] @ w[17]).abs() > 1e-3


def test_orthogonal_gaussian_rows_are_sign_symmetric() -> None:
    """Each entry is as often positive as negative (marginals of a Gaussian matrix).

    Plain QR ties each column's sign to the data (LAPACK makes diag(R) carry it), which made the
    first entry of every block negative and biased FAVOR+; this guards the sign correction.
    """
    g = torch.Generator().manual_seed(1)
    w = orthogonal_gaussian(16 * 400, 16, g).reshape(400, 16, 16)
    positive = (w > 0).double().mean(dim=0)  # per (row in block, column), over 400 blocks
    assert positive.min() > 0.3 and positive.max() < 0.7
    norms2 = (w * w).sum(dim=-1).mean()  # chi-square with 16 degrees of freedom
    assert 14.0 < norms2 < 18.0


def test_linear_attention_matches_loops() -> None:
    g = torch.Generator().manual_seed(2)
    q, k = (torch.rand(2, n, 4, generator=g, dtype=torch.float64) for n in (3, 5))  # positive features
    v = torch.randn(2, 5, 2, generator=g, dtype=torch.float64)
    got = linear_attention(q, k, v)
    for h in range(2):
        for i in range(3):
            w = [float(q[h, i] @ k[h, j]) for j in range(5)]
            want = sum(wj * v[h, j] for j, wj in enumerate(w)) / sum(w)
            torch.testing.assert_close(got[h, i], want, rtol=1e-12, atol=1e-12)


def favor_error(nb_features: int, seed: int) -> float:
    """Relative error of FAVOR+ vs exact softmax(q k^T / sqrt(d)) v for one random draw."""
    g = torch.Generator().manual_seed(seed)
    h, m, d = 2, 48, 16
    q, k = (0.5 * torch.randn(h, m, d, generator=g, dtype=torch.float64) for _ in range(2))
    v = torch.randn(h, m, d, generator=g, dtype=torch.float64)
    exact = torch.softmax(q @ k.transpose(-1, -2) / math.sqrt(d), dim=-1) @ v
    proj = orthogonal_gaussian(nb_features, d, g).double()
    approx = linear_attention(softmax_kernel(q, proj, is_query=True), softmax_kernel(k, proj, is_query=False), v)
    return float((approx - exact).norm() / exact.norm())


def test_favor_approaches_softmax_attention() -> None:
    errors = [np.mean([favor_error(f, seed) for seed in range(4)]) for f in (16, 256, 4096)]
    assert errors[0] > errors[1] > errors[2]
    assert errors[2] < 0.08  # ≈ 0.04 measured; Monte Carlo error shrinks as 1/sqrt(features)
    assert errors[0] > 0.2  # 16 features are genuinely rough: the test does measure something


def performer_features(data: torch.Tensor, projection: torch.Tensor, *, is_query: bool,
                       eps: float = 1e-4) -> torch.Tensor:
    """performer-pytorch's ``softmax_kernel``, transcribed: the oracle for ours."""
    d = data.shape[-1]
    normalizer = d ** -0.25
    ratio = projection.shape[0] ** -0.5
    dash = (data * normalizer) @ projection.T
    diag = (data ** 2).sum(dim=-1, keepdim=True) / 2.0 * normalizer ** 2
    stab = dash.amax(dim=-1, keepdim=True) if is_query else dash.amax(dim=(-1, -2), keepdim=True)
    return ratio * (torch.exp(dash - diag - stab) + eps)


def test_softmax_kernel_is_performers_up_to_the_constants_that_cancel() -> None:
    """Ours leaves out F^-1/2 and folds the scales: same features up to that factor, same attention."""
    g = torch.Generator().manual_seed(7)
    proj = orthogonal_gaussian(12, 6, g).double()
    q, k, v = (torch.randn(3, 40, 6, generator=g, dtype=torch.float64) * 1.5 for _ in range(3))
    for x, is_query in ((q, True), (k, False)):
        ours, ref = softmax_kernel(x, proj, is_query=is_query), performer_features(x, proj, is_query=is_query)
        torch.testing.assert_close(ours * 12 ** -0.5, ref, rtol=1e-12, atol=0)
    ours = linear_attention(softmax_kernel(q, proj, is_query=True), softmax_kernel(k, proj, is_query=False), v)
    ref = linear_attention(performer_features(q, proj, is_query=True), performer_features(k, proj, is_query=False), v)
    torch.testing.assert_close(ours, ref, rtol=1e-12, atol=1e-14)


def test_linear_attention_floor_on_products_equals_floor_on_features() -> None:
    """eps folded into the products by linearity = eps added to every feature (with and without segments)."""
    g = torch.Generator().manual_seed(8)
    q, k = (torch.rand(2, 30, 5, generator=g, dtype=torch.float64) for _ in range(2))
    v = torch.randn(2, 30, 3, generator=g, dtype=torch.float64)
    eps = 0.25  # large, so a mistake shows
    want = linear_attention(q + eps, k + eps, v)
    torch.testing.assert_close(linear_attention(q, k, v, eps=eps), want, rtol=1e-12, atol=1e-14)
    segments = torch.zeros(2, 30, dtype=torch.float64)
    segments[0, :12], segments[1, 12:] = 1, 1
    torch.testing.assert_close(linear_attention(q, k, v, segments, eps=eps),
                               linear_attention(q + eps, k + eps, v, segments), rtol=1e-12, atol=1e-14)


def test_attention_heads_split_by_hand() -> None:
    """The head split (one projection, then Reshape + Transpose) = the projection by hand, per head."""
    torch.manual_seed(4)
    attn = FavorCrossAttention(dim=6, heads=3, dim_head=4, nb_features=5, redraw_interval=0).double()
    x = torch.randn(7, 6, dtype=torch.float64)
    # Independent of heads_of: head h = columns h*D .. (h+1)*D of x W^T.
    by_hand = torch.stack([x @ attn.to_q.weight[h * 4:(h + 1) * 4].T for h in range(3)])
    torch.testing.assert_close(attn.heads_of(attn.to_q, x), by_hand, rtol=1e-12, atol=1e-12)


def test_graph_form_is_the_same_model(dense_prep) -> None:
    """The whole model in the exported form gives the eager outputs; the switch is restored on exit."""
    torch.manual_seed(5)
    model = build(ScanConfig.small()).eval()
    feeds = feeds_to_torch(dense_prep.feeds)
    with torch.no_grad():
        eager = model(feeds)
        with graph_form(model):
            assert all(m.batched_products for m in model.modules() if isinstance(m, SubMConv))
            exported_form = model(feeds)
    assert not any(m.batched_products for m in model.modules() if isinstance(m, SubMConv))
    for name in OUTPUTS:
        torch.testing.assert_close(exported_form[name], eager[name], rtol=1e-5, atol=1e-5)


def test_softmax_kernel_keys_may_be_empty() -> None:
    proj = orthogonal_gaussian(8, 4, torch.Generator().manual_seed(3))
    assert softmax_kernel(torch.zeros(2, 0, 4), proj, is_query=False).shape == (2, 0, 8)
    assert softmax_kernel(torch.zeros(2, 0, 4), proj, is_query=True).shape == (2, 0, 8)
    no_keys = torch.zeros(2, 0, dtype=torch.float32)  # a training batch of two scans without keys
    assert softmax_kernel(torch.zeros(2, 0, 4), proj, is_query=False, segments=no_keys).shape == (2, 0, 8)


# ---------------------------------------------------------------------------------------------
# The whole model
# ---------------------------------------------------------------------------------------------
def build(config: ScanConfig, seed: int = 0) -> ScanModel:
    torch.manual_seed(seed)
    return ScanModel(config)


def test_model_is_invariant_to_point_order() -> None:
    rng = np.random.default_rng(40)
    pts = conv_scene(rng, 500)
    pts = np.concatenate([pts, np.array([[9.0, 1, 1, 0.2], [np.nan, 0, 0, 0]], np.float32)])
    perm = rng.permutation(len(pts))
    model = build(SMALL_BOX).eval()
    a, b = preprocess(pts, SMALL_BOX), preprocess(pts[perm], SMALL_BOX)
    with torch.no_grad():
        out_a, out_b = model(feeds_to_torch(a.feeds)), model(feeds_to_torch(b.feeds))
    row_a = {int(i): r for r, i in enumerate(a.in_range)}
    to_a = torch.tensor([row_a[int(perm[i])] for i in b.in_range])
    assert len(to_a) == len(pts) - 2
    for name in ("semantic_logits", "offsets"):
        torch.testing.assert_close(out_b[name], out_a[name][to_a], rtol=1e-5, atol=1e-5)
    heat_a = {tuple(c): h for c, h in zip(a.bev_coords.tolist(), out_a["heatmap"].tolist())}
    heat_b = {tuple(c): h for c, h in zip(b.bev_coords.tolist(), out_b["heatmap"].tolist())}
    assert heat_a.keys() == heat_b.keys()
    assert all(heat_b[c] == pytest.approx(heat_a[c], abs=1e-6) for c in heat_a)


@pytest.fixture(scope="module")
def dense_prep():
    return preprocess(dense_scene(np.random.default_rng(50)), ScanConfig.small())


def test_training_step_reaches_every_parameter(dense_prep) -> None:
    cfg = ScanConfig.small()
    prep = dense_prep
    # Every kernel offset has pairs at every scale, so every weight slice can get a gradient.
    for kmap in [kernel_map(k) for k in range(3)] + [kernel_map(BEV)]:
        kernel = len(kmap.offsets)
        assert set(prep.feeds[kmap.chunk_offset]) == set(range(kernel)) - {kmap.centre}, kmap.prefix
    model = build(cfg).train()
    out = model(feeds_to_torch(prep.feeds))
    m = [len(c) for c in prep.voxel_coords]
    assert set(out) == TRAIN_OUTPUTS | {"voxel_logits_b2", "voxel_logits_b3", "voxel_logits_b4"}
    assert out["voxel_logits_b2"].shape == (m[1], cfg.num_classes)
    assert out["voxel_logits_b3"].shape == out["voxel_logits_b4"].shape == (m[2], cfg.num_classes)
    g = torch.Generator().manual_seed(51)
    loss = sum((o * torch.randn(o.shape, generator=g)).sum() for o in out.values())
    loss.backward()
    for name, p in model.named_parameters():
        assert p.grad is not None, f"{name} gets no gradient"
        assert p.grad.abs().sum() > 0, f"{name} gets a zero gradient"
        if name.endswith("conv.weight"):  # SubMConv [K, Cin, Cout]: each kernel offset separately
            per_offset = p.grad.abs().flatten(1).sum(dim=1)
            assert bool((per_offset > 0).all()), f"{name}: an offset gets no gradient"


def test_eval_outputs_shapes_and_heatmap_range(dense_prep) -> None:
    cfg = ScanConfig.small()
    prep = dense_prep
    model = build(cfg).eval()
    with torch.no_grad():
        out = model(feeds_to_torch(prep.feeds))
    n, mb = len(prep.in_range), len(prep.bev_coords)
    assert set(out) == OUTPUTS  # no training-only voxel_logits_*
    assert out["semantic_logits"].shape == (n, cfg.num_classes)
    assert out["offsets"].shape == (n, 2)
    assert out["heatmap"].shape == (mb,)
    assert out["semantic_argmax"].dtype == torch.int64 and out["semantic_argmax"].shape == (n,)
    floats = [v for k, v in out.items() if k != "semantic_argmax"]
    assert all(o.dtype == torch.float32 and torch.isfinite(o).all() for o in floats)
    assert float(out["heatmap"].min()) >= 0.0 and float(out["heatmap"].max()) <= 1.0
    # the argmax and its probability, against a float64 softmax of the logits
    logits = out["semantic_logits"].double()
    assert torch.equal(out["semantic_argmax"], logits.argmax(dim=1))
    torch.testing.assert_close(out["semantic_probability"].double(), torch.softmax(logits, 1).amax(1),
                               rtol=1e-5, atol=1e-7)


@pytest.mark.parametrize("pts", [
    np.zeros((0, 4), np.float32),
    np.array([[60, 0, 0, 0.5], [0, 0, np.inf, 0.5]], np.float32),
], ids=["empty", "all-outside"])
def test_empty_scan_gives_empty_outputs(pts: np.ndarray) -> None:
    cfg = ScanConfig.small()
    prep = preprocess(pts, cfg)
    check_feeds(prep.feeds, cfg)
    with torch.no_grad():
        out = build(cfg).eval()(feeds_to_torch(prep.feeds))
    assert set(out) == OUTPUTS
    assert out["semantic_logits"].shape == (0, cfg.num_classes)
    assert out["offsets"].shape == (0, 2) and out["heatmap"].shape == (0,)
    assert out["semantic_argmax"].shape == (0,) and out["semantic_probability"].shape == (0,)


def test_one_point_scan_forward() -> None:
    cfg = ScanConfig.small()
    prep = preprocess(np.array([[3.1, -7.3, -1.05, 0.4]], np.float32), cfg)
    with torch.no_grad():
        out = build(cfg).eval()(feeds_to_torch(prep.feeds))
    assert out["semantic_logits"].shape == (1, cfg.num_classes) and out["offsets"].shape == (1, 2)
    assert out["heatmap"].shape == (1,) and 0.0 <= float(out["heatmap"][0]) <= 1.0
    assert all(torch.isfinite(o).all() for o in out.values())


def test_feature_redraw_in_training_keeps_backward_working() -> None:
    """A redraw between the two uses of the shared attention in one forward must not break backward.

    With ``attn_redraw_interval = 2`` the redraw falls on the second use (b3+A1 → b4) of the first
    step; the default 1000 hits the same case at step 500.
    """
    cfg = SMALL_BOX.replace(attn_redraw_interval=2)
    prep = preprocess(conv_scene(np.random.default_rng(60), 300), cfg)
    feeds = feeds_to_torch(prep.feeds)
    model = build(cfg).train()
    attn = model.attention.layers[0].attn
    before = attn.projection.clone()
    for _ in range(2):
        out = model(feeds)
        sum(o.sum() for o in out.values()).backward()
    assert not torch.equal(attn.projection, before)
    assert "attention.layers.0.attn.projection" in model.state_dict()
    model.eval()
    frozen = attn.projection.clone()
    with torch.no_grad():
        for _ in range(3):
            model(feeds)
    assert torch.equal(attn.projection, frozen)  # fixed in eval mode (and so in the export)


def test_batched_attention_stays_within_each_scan() -> None:
    """With ``attn_batch`` (training batches) each scan's outputs equal those of the scan alone."""
    rng = np.random.default_rng(61)
    a, b = conv_scene(rng, 400), conv_scene(rng, 300)
    model = build(SMALL_BOX).eval()
    both = preprocess(np.concatenate([a, b]), SMALL_BOX, batch=np.repeat([0, 1], [len(a), len(b)]))
    feeds = feeds_to_torch(both.feeds)
    feeds["attn_batch"] = torch.from_numpy(both.voxel_coords[-1][:, 0].copy())
    with torch.no_grad():
        out = model(feeds)
        alone = [model(feeds_to_torch(preprocess(x, SMALL_BOX).feeds)) for x in (a, b)]
    first = torch.from_numpy(both.batch == 0)
    for name in ("semantic_logits", "offsets"):
        torch.testing.assert_close(out[name][first], alone[0][name], rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(out[name][~first], alone[1][name], rtol=1e-5, atol=1e-5)
    # Without the segments the attention is global over the batch and the scans see each other.
    del feeds["attn_batch"]
    with torch.no_grad():
        mixed = model(feeds)
    assert not torch.allclose(mixed["semantic_logits"][first], alone[0]["semantic_logits"], atol=1e-5)


def test_batched_key_features_are_those_of_each_scan_alone() -> None:
    """With segments, the keys' stabiliser is each scan's own max: the features of a batch are the
    features of each scan computed alone (the oracle), and so is the attention with FAVOR's floor.
    The keys of the second scan are scaled so that its max is far above the first scan's."""
    g = torch.Generator().manual_seed(7)
    proj = orthogonal_gaussian(16, 8, g).double()
    ka, kb = torch.randn(2, 30, 8, generator=g).double(), 4.0 * torch.randn(2, 20, 8, generator=g).double()
    qa, qb = torch.randn(2, 30, 8, generator=g).double(), torch.randn(2, 20, 8, generator=g).double()
    va, vb = torch.randn(2, 30, 8, generator=g).double(), torch.randn(2, 20, 8, generator=g).double()
    segments = torch.zeros(2, 50, dtype=torch.float64)
    segments[0, :30], segments[1, 30:] = 1.0, 1.0
    both = softmax_kernel(torch.cat([ka, kb], dim=1), proj, is_query=False, eps=0.0, segments=segments)
    alone = torch.cat([softmax_kernel(x, proj, is_query=False, eps=0.0) for x in (ka, kb)], dim=1)
    torch.testing.assert_close(both, alone, rtol=1e-12, atol=0.0)
    eps = 1e-3
    q = torch.cat([softmax_kernel(x, proj, is_query=True, eps=0.0) for x in (qa, qb)], dim=1)
    got = linear_attention(q, both, torch.cat([va, vb], dim=1), segments, eps=eps)
    want = torch.cat([linear_attention(softmax_kernel(x, proj, is_query=True, eps=0.0),
                                       softmax_kernel(k, proj, is_query=False, eps=0.0), v, eps=eps)
                      for x, k, v in ((qa, ka, va), (qb, kb, vb))], dim=1)
    torch.testing.assert_close(got, want, rtol=1e-10, atol=1e-12)
    # The batch's max instead (the keys alone): the first scan's attention changes.
    pooled = softmax_kernel(torch.cat([ka, kb], dim=1), proj, is_query=False, eps=0.0)
    mixed = linear_attention(q, pooled, torch.cat([va, vb], dim=1), segments, eps=eps)
    assert not torch.allclose(mixed[:, :30], want[:, :30], rtol=1e-6, atol=1e-8)


def test_features_are_redrawn_once_per_interval_of_training_steps() -> None:
    cfg = SMALL_BOX.replace(attn_redraw_interval=3)
    feeds = feeds_to_torch(preprocess(conv_scene(np.random.default_rng(62), 200), cfg).feeds)
    model = build(cfg).train()
    attn = model.attention.layers[0].attn
    seen = [attn.projection.clone()]
    for _ in range(6):
        model(feeds)
        seen.append(attn.projection.clone())
    changed = [not torch.equal(x, y) for x, y in zip(seen, seen[1:])]
    assert changed == [False, False, True, False, False, True]


# ---------------------------------------------------------------------------------------------
# Size of the paper configuration
# ---------------------------------------------------------------------------------------------
def expected_parameters(cfg: ScanConfig) -> tuple[int, int]:
    """(all, inference-only) parameter counts worked out from the architecture by hand."""
    c, inner, ncls = cfg.channels, cfg.attn_inner, cfg.num_classes
    bn = 2 * c  # BatchNorm / LayerNorm: weight and bias
    ssc3, ssc2 = 27 * c * c + bn, 9 * c * c + bn  # SubMConv (no bias) + BatchNorm
    mlp = lambda i, o: i * o + 2 * o  # Linear without bias + BatchNorm  # noqa: E731
    block = lambda i: (mlp(i, c) if i != c else 0) + cfg.ssc_per_block * ssc3 + c * c + (c * c + c) + bn  # noqa: E731
    backbone = block(cfg.point_in_features) + 3 * block(c)
    ff = c * c * cfg.attn_ff_mult + c * cfg.attn_ff_mult + c * cfg.attn_ff_mult * c + c
    layer = bn + bn + 3 * c * inner + (inner * c + c) + bn + ff
    attention = cfg.attn_depth * layer  # shared by both stages: counted once
    bev = cfg.bev_ssc_layers * ssc2 + c + 1
    heads = 3 * c * c + (c * c + c) + bn + mlp(c, c) + c * ncls + ncls + mlp(c, c) + 2 * c + 2
    mss = 3 * (cfg.mss_ssc_layers * ssc3 + c * ncls + ncls)
    inference = backbone + attention + bev + heads
    return inference + mss, inference


def test_paper_parameter_count() -> None:
    cfg = ScanConfig.paper()
    model = ScanModel(cfg)
    total, inference = parameter_count(model), parameter_count(model, inference_only=True)
    assert (total, inference) == expected_parameters(cfg)
    assert (total, inference) == (1_488_783, 1_152_918)
    assert expected_parameters(ScanConfig.small()) == (
        parameter_count(ScanModel(ScanConfig.small())),
        parameter_count(ScanModel(ScanConfig.small()), inference_only=True))


class _RecordingFeeds(dict):
    """A feeds dict that records the names the model reads."""

    def __init__(self, *args) -> None:
        super().__init__(*args)
        self.read: set[str] = set()

    def __getitem__(self, key):
        self.read.add(key)
        return super().__getitem__(key)


def test_contract_inputs_are_all_consumed(dense_prep) -> None:
    """The eval-mode forward reads every contract input, and without one of them it fails."""
    cfg = ScanConfig.small()
    feeds = _RecordingFeeds(feeds_to_torch(dense_prep.feeds))
    model = build(cfg).eval()
    with torch.no_grad():
        model(feeds)
    assert feeds.read == {s.name for s in input_specs(cfg)}
    for spec in input_specs(cfg)[::7]:
        partial = {k: v for k, v in feeds.items() if k != spec.name}
        with pytest.raises(KeyError, match=spec.name), torch.no_grad():
            model(partial)
