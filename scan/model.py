"""The SCAN network in torch (paper: "Approach" and "Network Details").

The model only gathers, multiplies and reduces over the index tables that ``scan.runtime.preprocess``
prepared (the graph contract), so the same module exports to a plain ONNX graph. ``forward`` takes
the contract's tensors by name and returns named tensors; losses and post-processing live elsewhere.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from contextlib import contextmanager

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from scan.runtime import contract
from scan.runtime.config import ScanConfig
from scan.runtime.contract import BEV, CENTRE_2D, CENTRE_3D, OFFSETS_2D, OFFSETS_3D, PoolTables

Feeds = dict[str, Tensor]
#: One grid's kernel map from the contract: (pairs [B, Q], chunk_offset [B], buckets [T_j, j] for j = 1..K).
KernelMapTensors = tuple[Tensor, Tensor, list[Tensor]]
#: One max-pooling map from the contract: (bucket tables [T_b, 2**b] for b = 0.., order [M]).
PoolMapTensors = tuple[list[Tensor], Tensor]


def kernel_map_tensors(feeds: Feeds, grid: int | str) -> KernelMapTensors:
    """The kernel map of a grid (scale index or ``BEV``) taken from the feeds."""
    names = contract.kernel_map(grid)
    return feeds[names.pairs], feeds[names.chunk_offset], [feeds[n] for n in names.buckets]


def pool_map_tensors(feeds: Feeds, tables: PoolTables) -> PoolMapTensors:
    """One max-pooling map's tables taken from the feeds."""
    return [feeds[n] for n in tables.buckets], feeds[tables.order]


# --------------------------------------------------------------------------------------------
# Sparse primitives
# --------------------------------------------------------------------------------------------
def take_rows(x: Tensor, index: Tensor) -> Tensor:
    """Rows of ``x`` [S, C] at an int64 index of any shape → [*index.shape, C].

    ``embedding`` exports to one ONNX ``Gather`` with the index as it is (``index_select`` needs a
    flat index and two Reshapes around it, 570 extra graph nodes in the paper configuration; plain
    ``x[index]`` with a 2-D index lowers to the slower GatherND).
    """
    return F.embedding(index, x)


def segment_max(x: Tensor, tables: list[Tensor], order: Tensor) -> Tensor:
    """Max-pool rows of ``x`` [S, C] into destinations with power-of-two bucket tables.

    tables[b]: int64[T_b, 2**b] source rows of each destination in bucket b (padded by repetition);
    order: int64[M] row of each destination in the concatenated bucket outputs. Returns [M, C].
    """
    pooled = torch.cat([take_rows(x, t).amax(dim=1) for t in tables], dim=0)
    return take_rows(pooled, order)


class SubMConv(nn.Module):
    """Submanifold sparse convolution (Graham et al. 2018) as gathers and matrix products.

    ``y[v] = x[v] W_centre + sum over existing neighbours u = v + d of x[u] W_d``. The products are
    computed for the existing pairs only: one Gather of all pairs, in chunks of Q pairs of one
    offset, and one batched MatMul of each chunk by its offset's weight, so every product lands in
    one [B * Q, C] tensor. Each voxel's products are summed by a Gather + ReduceSum over its
    neighbour-count bucket (voxels come sorted by count, so the buckets are contiguous blocks of
    rows and no scatter is needed).
    """

    def __init__(self, in_channels: int, out_channels: int, *, dims: int = 3, bias: bool = False) -> None:
        super().__init__()
        k = len(OFFSETS_3D) if dims == 3 else len(OFFSETS_2D)
        self.centre = CENTRE_3D if dims == 3 else CENTRE_2D
        #: The exported graph's form of ``pair_products`` (see ``graph_form``).
        self.batched_products = False
        self.weight = nn.Parameter(torch.empty(k, in_channels, out_channels))
        self.bias = nn.Parameter(torch.zeros(out_channels)) if bias else None
        # Kaiming-uniform over the whole kernel's fan-in, as a dense conv would use.
        bound = 1.0 / math.sqrt(in_channels * k)
        nn.init.uniform_(self.weight, -bound * math.sqrt(3.0), bound * math.sqrt(3.0))

    def pair_products(self, x: Tensor, pairs: Tensor, chunk_offset: Tensor) -> Tensor:
        """Products of every chunked pair row with its offset's weight: [B * Q, Cout].

        Two forms of the same products in the same layout. ``batched_products`` (set by
        ``graph_form`` for export): one Gather and one batched MatMul, each chunk by its offset's
        weight, the fastest form in onnxruntime and the only traceable one (the other reads the
        chunk offsets as Python ints). Otherwise (training, the benchmark's torch side): one Gather
        and MatMul per offset over its consecutive chunks, 10–20 % faster in eager torch than its
        bmm (measured on the real sample, C = 64, 1 thread).
        """
        if self.batched_products:
            products = torch.matmul(take_rows(x, pairs), torch.index_select(self.weight, 0, chunk_offset))
            return products.reshape(-1, products.shape[-1])
        kernels, counts = torch.unique_consecutive(chunk_offset, return_counts=True)
        parts, start = [], 0
        for k, n in zip(kernels.tolist(), counts.tolist()):
            parts.append(take_rows(x, pairs[start: start + n].reshape(-1)) @ self.weight[k])
            start += n
        if not parts:
            return x.new_zeros(0, self.weight.shape[2])
        return torch.cat(parts, dim=0)

    def forward(self, x: Tensor, pairs: Tensor, chunk_offset: Tensor, buckets: list[Tensor]) -> Tensor:
        """x: float32[M, Cin] → float32[M, Cout]; pairs, chunk_offset, buckets: the contract's ``conv_*`` tables."""
        products = self.pair_products(x, pairs, chunk_offset)
        # Voxels without neighbours come first and get no neighbour term.
        lonely = x.shape[0] - sum(t.shape[0] for t in buckets)
        summed = torch.cat([products.new_zeros(lonely, products.shape[1])]
                           + [take_rows(products, t).sum(dim=1) for t in buckets], dim=0)
        y = x @ self.weight[self.centre] + summed
        if self.bias is not None:
            y = y + self.bias
        return y


@contextmanager
def graph_form(model: nn.Module) -> Iterator[nn.Module]:
    """Within the block, every ``SubMConv`` of ``model`` computes its products in the exported form.

    The exporter traces the model inside this block. Both forms compute the same products in the
    same layout (tested against a dense convolution), so the graph is the function that trains. An
    explicit switch rather than ``torch.compiler.is_compiling()``, which ``torch.compile`` of a
    training model would flip too. Restores each layer's previous form on exit.
    """
    convs = [m for m in model.modules() if isinstance(m, SubMConv)]
    before = [m.batched_products for m in convs]
    for m in convs:
        m.batched_products = True
    try:
        yield model
    finally:
        for m, b in zip(convs, before):
            m.batched_products = b


class SSC(nn.Module):
    """Submanifold convolution → BatchNorm → ReLU."""

    def __init__(self, in_channels: int, out_channels: int, *, dims: int = 3) -> None:
        super().__init__()
        self.conv = SubMConv(in_channels, out_channels, dims=dims)
        self.norm = nn.BatchNorm1d(out_channels)

    def forward(self, x: Tensor, kmap: KernelMapTensors) -> Tensor:
        return F.relu(self.norm(self.conv(x, *kmap)))


def mlp(in_channels: int, out_channels: int) -> nn.Sequential:
    """Linear → BatchNorm → ReLU on point or voxel rows."""
    return nn.Sequential(nn.Linear(in_channels, out_channels, bias=False),
                         nn.BatchNorm1d(out_channels), nn.ReLU())


# --------------------------------------------------------------------------------------------
# Backbone
# --------------------------------------------------------------------------------------------
class DualBlock(nn.Module):
    """One backbone block: point features in, point and sparse voxel features out.

    Voxelises the incoming point features by max pooling at the block's scale, encodes them with
    SSC layers, and projects back to the points with an MLP over [point feature, its voxel's
    feature] (paper: "sparse features are projected back to point features ... by MLPs"). Only b1,
    whose input is the raw 7-feature point, first lifts it to C channels with a point MLP. The
    projection's first layer is split (``W [f; v] = W_p f + W_v v``) so the voxel half is multiplied
    on the voxels before the gather: the same function, without an [N, 2C] concatenation.
    """

    def __init__(self, in_channels: int, channels: int, n_ssc: int) -> None:
        super().__init__()
        self.point_in = mlp(in_channels, channels) if in_channels != channels else nn.Identity()
        self.ssc = nn.ModuleList(SSC(channels, channels) for _ in range(n_ssc))
        self.out_point = nn.Linear(channels, channels, bias=False)
        self.out_voxel = nn.Linear(channels, channels, bias=True)
        self.out_norm = nn.BatchNorm1d(channels)

    def forward(self, points: Tensor, pool: VoxelPooling, kmap: KernelMapTensors, p2v: Tensor) -> tuple[Tensor, Tensor]:
        """points: [N, Cin] → (point features [N, C], voxel features [M, C] in the contract's order)."""
        f = self.point_in(points)
        v = pool(f)
        for layer in self.ssc:
            v = layer(v, kmap)
        # Linear(f) + g, not f @ W^T + g: onnxruntime would fuse the latter into one Gemm that first
        # copies its [N, C] addend into the output (measured slower than Gemm + Add at 2 threads).
        p = F.relu(self.out_norm(self.out_point(f) + take_rows(self.out_voxel(v), p2v)))
        return p, v


class VoxelPooling:
    """Points → voxels at one scale index: the points → s max pool, then the chain of 2x pools."""

    def __init__(self, feeds: Feeds, config: ScanConfig, scale_index: int) -> None:
        self.steps = [pool_map_tensors(feeds, t) for t in contract.scale_pools(config, scale_index)]

    def __call__(self, x: Tensor) -> Tensor:
        for tables, order in self.steps:
            x = segment_max(x, tables, order)
        return x


# --------------------------------------------------------------------------------------------
# Cross-scale global attention (GKA / FAVOR+)
# --------------------------------------------------------------------------------------------
def position_encoding(coords: Tensor, channels: int) -> Tensor:
    """The paper's 3D sinusoidal position encoding: float32[M, 3] voxel coordinates → [M, channels].

    ``PE_2i = sin(x / 10000^(2i/d))``, ``PE_2i+1 = cos(…)`` with ``d = channels / 3``; the first block
    of channels encodes x, the middle y, the rest z. ``channels / 3`` is rarely an even integer (64 →
    21.3), so x and y take ``2 * round(channels / 6)`` channels each and z the rest; the exponent keeps
    the paper's ``d = channels / 3``.
    """
    d_model = channels / 3.0
    nxy = 2 * int(round(channels / 6.0))
    parts = []
    for axis, n in ((0, nxy), (1, nxy), (2, channels - 2 * nxy)):
        i = torch.arange(0, n, 2, dtype=torch.float32, device=coords.device)
        freq = torch.pow(10000.0, -i / d_model)  # 1 / 10000^(2i/d)
        ang = coords[:, axis : axis + 1] * freq  # [M, n/2]
        # flatten, not reshape(M, -1): the latter is ambiguous when M = 0 (an empty scan).
        pe = torch.stack([torch.sin(ang), torch.cos(ang)], dim=-1).flatten(1)
        parts.append(pe[:, :n])
    return torch.cat(parts, dim=1)


def orthogonal_gaussian(nb_rows: int, nb_columns: int, generator: torch.Generator | None = None) -> Tensor:
    """Orthogonal random features (Choromanski et al. 2020): [nb_rows, nb_columns].

    Blocks of orthonormal rows from QR of Gaussian matrices, each row rescaled by the norm of an
    independent Gaussian vector so marginals match an i.i.d. Gaussian matrix.
    """
    blocks = []
    for _ in range(math.ceil(nb_rows / nb_columns)):
        g = torch.randn(nb_columns, nb_columns, generator=generator)
        q, r = torch.linalg.qr(g)
        # QR leaves each column's sign tied to the data (LAPACK: diag(R) sign); without this fix the
        # rows are not isotropic and FAVOR+ is biased (its error stops shrinking with more features).
        q = q * torch.where(torch.diagonal(r) < 0, -1.0, 1.0)
        blocks.append(q.T)
    m = torch.cat(blocks, dim=0)[:nb_rows]
    norms = torch.randn(nb_rows, nb_columns, generator=generator).norm(dim=1)
    return norms[:, None] * m


#: FAVOR+'s floor on the random features (Performer's ``kernel_epsilon``).
FAVOR_EPS = 1e-4


def softmax_kernel(data: Tensor, projection: Tensor, *, is_query: bool, eps: float = FAVOR_EPS,
                   segments: Tensor | None = None) -> Tensor:
    """Positive random features of the softmax kernel (FAVOR+), up to a constant: [H, M, D] → [H, M, F].

    ``phi(x) = exp(w·x / d^¼ - |x|² / (2 √d) - max) + eps`` with Performer's stabiliser: the max of
    ``w·x / d^¼`` over each row for queries and over each head for keys. Performer's constant factor
    ``F^-½`` (like the max) cancels in the attention normalisation, since every feature of a query
    row, or of one head's keys, shares it, so it is left out. The scales are folded into constant
    weights and ``|x|²`` is a MatMul with a constant column: onnxruntime then makes three passes fewer
    over the features (measured: 12.0 → 9.4 ms per query/key pair at C = 64 on the real sample, 2 threads).

    segments: optional one-hot float [B, M] scan membership of the rows (training batches): the
    keys' stabiliser is then the max over each scan's own keys. The floor eps (added here, or by
    ``linear_attention``) is relative to the stabilised features, so a max over the whole batch
    would let one scan's keys change another scan's attention.
    """
    d = data.shape[-1]
    normalizer = d ** -0.25
    dash = torch.matmul(data, projection.T * normalizer)
    diag = torch.matmul(data * data, projection.new_full((d, 1), normalizer * normalizer / 2.0))
    if is_query:
        stab = dash.amax(dim=-1, keepdim=True)
    else:
        # One extra -inf row keeps the reduction defined for an empty scan (Mk = 0); it never wins.
        row_max = F.pad(dash.amax(dim=-1, keepdim=True), (0, 0, 0, 1), value=float("-inf"))
        if segments is None:
            stab = row_max.amax(dim=-2, keepdim=True)
        else:
            member = segments.T.bool()[None]  # [1, M, B]
            masked = F.pad(torch.where(member, row_max[:, :-1], float("-inf")), (0, 0, 0, 1), value=float("-inf"))
            per_scan = masked.amax(dim=-2, keepdim=True)  # [H, 1, B]; -inf for a scan without keys
            stab = torch.where(member, per_scan, 0.0).sum(dim=-1, keepdim=True)  # [H, M, 1]: its scan's max
    return torch.exp(dash - (diag + stab)) + eps


def linear_attention(q: Tensor, k: Tensor, v: Tensor, segments: Tensor | None = None, *,
                     eps: float = 0.0) -> Tensor:
    """Non-causal linear attention on features: q [H, Mq, F], k [H, Mk, F], v [H, Mk, D] → [H, Mq, D].

    The features used are ``q + eps`` and ``k + eps`` (FAVOR+'s floor, see ``softmax_kernel``).
    Without segments the floor is applied to the small products instead of the features, by
    linearity (``(k + eps)^T v = k^T v + eps 1^T v``, and the same for the sums and for q): the same
    function with two passes fewer over the [H, M, F] features.
    segments: optional one-hot float [B, M] (M = Mq = Mk) of the scan each row belongs to, for
    training batches: each query then attends only to the keys of its own scan.
    """
    if segments is None:
        # Batched MatMuls rather than einsum: onnxruntime's Einsum kernel is several times slower.
        k_sum = k.sum(dim=-2, keepdim=True).transpose(-1, -2)  # [H, F, 1]
        context = torch.matmul(k.transpose(-1, -2), v)  # [H, F, D]
        if eps:
            k_sum = k_sum + eps * k.shape[-2]
            context = context + eps * v.sum(dim=-2, keepdim=True)
            num = torch.matmul(q, context) + eps * context.sum(dim=-2, keepdim=True)
            return num / (torch.matmul(q, k_sum) + eps * k_sum.sum(dim=-2, keepdim=True))
        return torch.matmul(q, context) / torch.matmul(q, k_sum)
    q, k = q + eps, k + eps
    k_seg = k.unsqueeze(1) * segments[None, :, :, None]  # [H, B, M, F]
    k_sum = k_seg.sum(dim=-2)  # [H, B, F]
    context = torch.einsum("hbnf,hnd->hbfd", k_seg, v)
    num = torch.einsum("hnf,hbfd->hbnd", q, context)
    denom = torch.einsum("hnf,hbf->hbn", q, k_sum)
    pick = segments[None, :, :]  # [1, B, M]
    return (num * pick[..., None]).sum(dim=1) / (denom * pick).sum(dim=1).unsqueeze(-1)


class FavorCrossAttention(nn.Module):
    """Generalized Kernelizable Attention (Performer FAVOR+) from a context onto queries."""

    def __init__(self, dim: int, heads: int, dim_head: int, nb_features: int, redraw_interval: int,
                 seed: int = 0) -> None:
        super().__init__()
        inner = heads * dim_head
        self.heads, self.dim_head = heads, dim_head
        self.to_q = nn.Linear(dim, inner, bias=False)
        self.to_k = nn.Linear(dim, inner, bias=False)
        self.to_v = nn.Linear(dim, inner, bias=False)
        self.to_out = nn.Linear(inner, dim)
        self.redraw_interval = redraw_interval
        self._generator = torch.Generator().manual_seed(seed)
        # A buffer: fixed in eval mode, saved in the state dict, exported as a constant.
        self.register_buffer("projection", orthogonal_gaussian(nb_features, dim_head, self._generator))

    def redraw(self) -> None:
        """Draw fresh orthogonal random features (training only)."""
        # Replaced, not copied into: the shared attention runs twice per forward, and an in-place
        # update between the two uses corrupts the tensor autograd saved from the first one.
        self.projection = orthogonal_gaussian(self.projection.shape[0], self.dim_head,
                                              self._generator).to(self.projection.device)

    def heads_of(self, linear: nn.Linear, x: Tensor) -> Tensor:
        """A bias-free projection split into heads: x [M, dim] → [H, M, D].

        Exported as MatMul by the constant [dim, H·D] → Reshape → Transpose. A MatMul of [1, M, dim]
        by per-head blocks [H, dim, D] would give [H, M, D] without the Transpose, but OpenVINO's
        FullyConnected cannot run a constant right operand with a batch dimension.
        """
        return linear(x).reshape(-1, self.heads, self.dim_head).transpose(0, 1)

    def forward(self, x: Tensor, context: Tensor, pe_x: Tensor, pe_context: Tensor,
                segments: Tensor | None = None) -> Tensor:
        """x: [Mq, dim] queries, context: [Mk, dim]; PE added to query and key inputs. → [Mq, dim].

        segments: optional one-hot [B, M] scan membership (training batches; see linear_attention).
        """
        h, d = self.heads, self.dim_head
        q = self.heads_of(self.to_q, x + pe_x)
        k = self.heads_of(self.to_k, context + pe_context)
        v = self.heads_of(self.to_v, context)
        # The features' floor eps is applied inside linear_attention, on the smaller products.
        q = softmax_kernel(q, self.projection, is_query=True, eps=0.0)
        k = softmax_kernel(k, self.projection, is_query=False, eps=0.0, segments=segments)
        out = linear_attention(q, k, v, segments, eps=FAVOR_EPS)  # [H, Mq, D]
        return self.to_out(out.transpose(0, 1).reshape(-1, h * d))


class AttentionLayer(nn.Module):
    """Pre-norm Performer layer: cross-attention then feed-forward, each residual."""

    def __init__(self, config: ScanConfig, seed: int) -> None:
        super().__init__()
        c = config.channels
        self.norm_q = nn.LayerNorm(c)
        self.norm_ctx = nn.LayerNorm(c)
        self.attn = FavorCrossAttention(c, config.attn_heads, config.attn_dim_head,
                                        config.attn_nb_features, config.attn_redraw_interval, seed)
        self.norm_ff = nn.LayerNorm(c)
        self.ff = nn.Sequential(nn.Linear(c, c * config.attn_ff_mult), nn.GELU(),
                                nn.Linear(c * config.attn_ff_mult, c))

    def forward(self, x: Tensor, context: Tensor, pe: Tensor, segments: Tensor | None = None) -> Tensor:
        x = x + self.attn(self.norm_q(x), self.norm_ctx(context), pe, pe, segments)
        return x + self.ff(self.norm_ff(x))


class CrossScaleAttention(nn.Module):
    """Cross-scale global attention of depth ``attn_depth``: queries of block b_n, context aligned from b_{n-1}.

    Used twice with the same weights (paper: the b2→b3 and A1→b4 stages share weights).
    """

    def __init__(self, config: ScanConfig) -> None:
        super().__init__()
        self.layers = nn.ModuleList(AttentionLayer(config, seed=1000 + i) for i in range(config.attn_depth))

    def forward(self, query: Tensor, context: Tensor, pe: Tensor, segments: Tensor | None = None) -> Tensor:
        x = query
        for layer in self.layers:
            x = layer(x, context, pe, segments)
        return x


# --------------------------------------------------------------------------------------------
# The network
# --------------------------------------------------------------------------------------------
class ScanModel(nn.Module):
    """SCAN: backbone of four dual blocks, cross-scale attention, BEV sparse centroid head, point heads.

    ``forward(feeds)`` takes the contract's tensors by name (``scan.runtime.contract.input_names``)
    and returns ``semantic_logits`` [N, num_classes], ``offsets`` [N, 2] (metres) and ``heatmap``
    [MB] (sigmoid scores); in eval mode also ``semantic_argmax`` int64[N] (index of the largest
    logit) and ``semantic_probability`` [N] (its softmax probability); in training mode also
    ``voxel_logits_b2..b4`` [Mk, num_classes] of the multi-scale sparse supervision head, which is
    not built into the exported graph.
    """

    def __init__(self, config: ScanConfig) -> None:
        super().__init__()
        self.config = config
        c = config.channels
        self.block_scale_index = [config.scales.index(s) for s in config.block_scales]
        ins = [config.point_in_features, c, c, c]
        self.blocks = nn.ModuleList(DualBlock(i, c, config.ssc_per_block) for i in ins)
        self.attention = CrossScaleAttention(config)
        self.bev_ssc = nn.ModuleList(SSC(c, c, dims=2) for _ in range(config.bev_ssc_layers))
        self.bev_out = nn.Linear(c, 1)
        # CenterNet's prior: initial scores ≈ 0.1 keep the focal loss stable at the start.
        nn.init.constant_(self.bev_out.bias, -2.19)
        # Point heads on [P_b2, P_b3, P_b4, P_A]; the first layer split per input (see DualBlock).
        self.fuse_points = nn.ModuleList(nn.Linear(c, c, bias=False) for _ in range(3))
        self.fuse_attention = nn.Linear(c, c, bias=True)
        self.fuse_norm = nn.BatchNorm1d(c)
        self.semantic_head = nn.Sequential(mlp(c, c), nn.Linear(c, config.num_classes))
        self.offset_head = nn.Sequential(mlp(c, c), nn.Linear(c, 2))
        # Multi-scale sparse supervision on b2..b4 (training only).
        self.mss_ssc = nn.ModuleList(
            nn.ModuleList(SSC(c, c) for _ in range(config.mss_ssc_layers)) for _ in range(3))
        self.mss_out = nn.ModuleList(nn.Linear(c, config.num_classes) for _ in range(3))
        #: Training-mode forwards so far: the clock of the attention's random-feature redraws.
        self.training_forwards = 0

    def forward(self, feeds: Feeds) -> dict[str, Tensor]:
        cfg = self.config
        if self.training and cfg.attn_redraw_interval > 0:
            # Counted per training forward (the shared attention runs twice per forward).
            self.training_forwards += 1
            if self.training_forwards % cfg.attn_redraw_interval == 0:
                for m in self.modules():
                    if isinstance(m, FavorCrossAttention):
                        m.redraw()
        x = feeds["point_features"]
        point_feats: list[Tensor] = []
        voxel_feats: list[Tensor] = []
        for block, k in zip(self.blocks, self.block_scale_index):
            x, v = block(x, VoxelPooling(feeds, cfg, k), kernel_map_tensors(feeds, k),
                         feeds[contract.point_to_voxel(k)])
            point_feats.append(x)
            voxel_feats.append(v)

        # Cross-scale attention. Sparse alignment of b2 to 4s is a max pool whose destinations the
        # pre-processing already put in b3's voxel order, so the paper's Rearrange is built in.
        last = len(cfg.scales) - 1
        k2 = self.block_scale_index[1]
        aligned = voxel_feats[1]
        for k in range(k2 + 1, last + 1):
            aligned = segment_max(aligned, *pool_map_tensors(feeds, contract.chain_pool(cfg, k)))
        pe = position_encoding(feeds["attn_coords"], cfg.channels)
        segments = None
        if "attn_batch" in feeds:
            # Training batches: one-hot scan membership keeps the global attention within each scan.
            # Not a graph input: the exported graph serves one scan, where this is the identity.
            ab = feeds["attn_batch"]
            segments = (ab[None, :] == torch.arange(int(ab.max()) + 1 if ab.numel() else 1,
                                                    device=ab.device)[:, None]).to(pe.dtype)
        a1 = self.attention(voxel_feats[2], aligned, pe, segments)
        attn = self.attention(voxel_feats[3], a1, pe, segments)

        # BEV sparse centroid distribution: flatten z (max over each column), SSC on the BEV grid.
        bev = segment_max(attn, *pool_map_tensors(feeds, contract.bev_pool(cfg)))
        kmap = kernel_map_tensors(feeds, BEV)
        for layer in self.bev_ssc:
            bev = layer(bev, kmap)
        heatmap = torch.sigmoid(self.bev_out(bev)).reshape(-1)

        # Point heads on the concatenated point features of b2, b3, b4 and the attention.
        fused = take_rows(self.fuse_attention(attn), feeds[contract.point_to_voxel(last)])
        for lin, p in zip(self.fuse_points, point_feats[1:]):
            fused = fused + lin(p)
        fused = F.relu(self.fuse_norm(fused))
        logits = self.semantic_head(fused)
        out = {
            "semantic_logits": logits,
            "offsets": self.offset_head(fused),
            "heatmap": heatmap,
        }
        if not self.training:
            # Contract v3's per-point class and its probability: cheap here, costly in numpy.
            out["semantic_argmax"] = logits.argmax(dim=1)
            out["semantic_probability"] = torch.softmax(logits, dim=1).amax(dim=1)
        if self.training:
            for i, (layers, head) in enumerate(zip(self.mss_ssc, self.mss_out)):
                k = self.block_scale_index[i + 1]
                kmap = kernel_map_tensors(feeds, k)
                v = voxel_feats[i + 1]
                for layer in layers:
                    v = layer(v, kmap)
                out[f"voxel_logits_b{i + 2}"] = head(v)
        return out


def parameter_count(model: nn.Module, *, inference_only: bool = False) -> int:
    """Number of parameters; ``inference_only`` leaves out the training-only MSS head."""
    return sum(p.numel() for n, p in model.named_parameters()
               if not (inference_only and n.startswith("mss_")))
