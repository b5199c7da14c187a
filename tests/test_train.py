"""Training: targets, losses, augmentation, batching, the loop, exact resume, DDP and ``scan-train``."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from click.testing import CliRunner
from helpers import box_points, tiny_arrays, tiny_sample, write_tiny_tree

from scan.data import (
    Augmentation,
    BatchDataset,
    KittiSource,
    MemorySource,
    NuScenesSource,
    apply_augmentation,
    epoch_batches,
    make_batch,
    random_augmentation,
    steps_per_epoch,
)
from scan.losses import (
    LOSS_TERMS,
    heatmap_focal_loss,
    lovasz_softmax,
    offset_l1_loss,
    scan_losses,
    semantic_focal_loss,
    voxel_l1_loss,
)
from scan.model import ScanModel
from scan.runtime.config import ScanConfig
from scan.runtime.contract import point_to_voxel
from scan.runtime.io import pack_label, write_bin
from scan.runtime.preprocess import preprocess
from scan.targets import block_scale_indices, build_targets, instance_keys_kitti, kitti_targets
from scan.train import TrainSettings, train, train_step, validate
from scan.checkpoint import load_model, load_training_checkpoint

SMALL = ScanConfig.small()
REPO = Path(__file__).resolve().parents[1]


# ------------------------------------------------------------------------------------------------
# Losses against oracles
# ------------------------------------------------------------------------------------------------
def test_heatmap_focal_loss_matches_loop() -> None:
    rng = np.random.default_rng(0)
    scores = rng.uniform(0.0, 1.0, 40)
    scores[:2] = [0.0, 1.0]  # exercise the clamp
    target = rng.uniform(0.0, 0.99, 40)
    target[[3, 17, 30]] = 1.0
    total, peaks = 0.0, 0
    for p, y in zip(scores, target):
        p = min(max(p, 1e-4), 1 - 1e-4)
        if y == 1.0:
            total += (1 - p) ** 2 * math.log(p)
            peaks += 1
        else:
            total += (1 - y) ** 4 * p ** 2 * math.log(1 - p)
    want = -total / peaks
    got = heatmap_focal_loss(torch.tensor(scores, dtype=torch.float64), torch.tensor(target, dtype=torch.float64))
    assert float(got) == pytest.approx(want, rel=1e-12)


def test_heatmap_focal_loss_without_peaks_is_unnormalised() -> None:
    scores = torch.tensor([0.2, 0.5], dtype=torch.float64)
    target = torch.tensor([0.0, 0.5], dtype=torch.float64)
    want = -(0.2 ** 2 * math.log(0.8) + 0.5 ** 4 * 0.5 ** 2 * math.log(0.5))
    assert float(heatmap_focal_loss(scores, target)) == pytest.approx(want, rel=1e-12)


def test_semantic_focal_loss_matches_loop() -> None:
    rng = np.random.default_rng(1)
    logits = rng.normal(size=(9, 4))
    target = np.array([0, 1, 2, 3, 4, 0, 2, 4, 1])
    terms = []
    for row, t in zip(logits, target):
        if t == 0:
            continue
        e = [math.exp(v) for v in row]
        p = e[t - 1] / sum(e)
        terms.append(-((1 - p) ** 2) * math.log(p))
    got = semantic_focal_loss(torch.tensor(logits), torch.tensor(target))
    assert float(got) == pytest.approx(sum(terms) / len(terms), rel=1e-12)


def jaccard_loss(fg: set[int], mis: set[int]) -> float:
    """The Jaccard loss |mis| / |fg ∪ mis| of the class's points ``fg`` when the points ``mis`` are mispredicted."""
    return len(mis) / len(fg | mis) if mis else 0.0


def _lovasz_oracle(probs: np.ndarray, target: np.ndarray) -> float:
    """The Lovász extension of the Jaccard loss, evaluated from its definition (sets, no cumsum trick)."""
    keep = target > 0
    probs, labels = probs[keep], target[keep] - 1
    losses = []
    for c in range(probs.shape[1]):
        fg = {i for i in range(len(labels)) if labels[i] == c}
        if not fg:
            continue
        m = [abs((1.0 if i in fg else 0.0) - probs[i, c]) for i in range(len(labels))]
        order = sorted(range(len(m)), key=lambda i: -m[i])
        value, prefix, prev = 0.0, set(), 0.0
        for i in order:
            prefix.add(i)
            cur = jaccard_loss(fg, prefix)
            value += m[i] * (cur - prev)
            prev = cur
        losses.append(value)
    return sum(losses) / len(losses)


def test_lovasz_softmax_matches_extension_formula() -> None:
    rng = np.random.default_rng(2)
    logits = rng.normal(size=(11, 4))
    probs = np.exp(logits) / np.exp(logits).sum(1, keepdims=True)
    target = np.array([1, 1, 2, 0, 2, 2, 4, 0, 1, 4, 2])  # class 3 absent: not averaged
    got = lovasz_softmax(torch.tensor(probs), torch.tensor(target))
    assert float(got) == pytest.approx(_lovasz_oracle(probs, target), rel=1e-12)


def test_lovasz_softmax_of_hard_predictions_is_one_minus_iou() -> None:
    pred = np.array([1, 1, 2, 2, 2, 3, 1])
    target = np.array([1, 2, 2, 2, 3, 3, 0])
    probs = np.eye(3)[pred - 1]
    keep = target > 0
    ious = []
    for c in (1, 2, 3):
        inter = np.sum((pred == c) & (target == c) & keep)
        union = np.sum(((pred == c) | (target == c)) & keep)
        ious.append(inter / union)
    got = lovasz_softmax(torch.tensor(probs), torch.tensor(target))
    assert float(got) == pytest.approx(1.0 - np.mean(ious), rel=1e-12)


def test_offset_and_voxel_l1_use_their_masks() -> None:
    pred = torch.tensor([[1.0, 2.0], [0.0, 0.0], [5.0, -1.0]])
    target = torch.tensor([[0.0, 0.0], [9.0, 9.0], [4.0, 1.0]])
    mask = torch.tensor([True, False, True])
    assert float(offset_l1_loss(pred, target, mask)) == pytest.approx((3.0 + 3.0) / 2)
    none = offset_l1_loss(pred.requires_grad_(), target, torch.zeros(3, dtype=torch.bool))
    none.backward()
    assert none.item() == 0.0 and torch.equal(pred.grad, torch.zeros(3, 2))

    logits = torch.tensor([[0.0, 0.0], [math.log(3.0), 0.0], [7.0, -7.0]])
    soft = torch.tensor([[1.0, 0.0], [0.5, 0.5], [0.0, 0.0]])
    vmask = torch.tensor([True, True, False])
    # softmax rows: (0.5, 0.5) and (0.75, 0.25); L1 sums 1.0 and 0.5.
    assert float(voxel_l1_loss(logits, soft, vmask)) == pytest.approx(0.75)


def test_scan_losses_total_is_the_sum_of_the_terms() -> None:
    sample = tiny_sample(3)
    batch = make_batch([sample], SMALL)
    torch.manual_seed(0)
    model = ScanModel(SMALL).train()
    from scan.data import feeds_and_targets_to_torch

    feeds, targets = feeds_and_targets_to_torch(batch)
    out = model(feeds)
    losses = scan_losses(out, targets)
    assert tuple(losses) == LOSS_TERMS
    assert all(torch.isfinite(v) for v in losses.values())
    losses = {k: v.detach() for k, v in losses.items()}
    assert float(losses["loss"]) == pytest.approx(
        float(losses["heatmap"] + losses["offset"] + losses["semantic"] + losses["voxel"]), rel=1e-6)
    assert float(losses["semantic"]) == pytest.approx(
        float(losses["semantic_lovasz"] + losses["semantic_focal"]), rel=1e-6)
    assert float(losses["voxel"]) == pytest.approx(
        float(losses["voxel_b2"] + losses["voxel_b3"] + losses["voxel_b4"]), rel=1e-6)


# ------------------------------------------------------------------------------------------------
# Targets
# ------------------------------------------------------------------------------------------------


def _two_cars_scan() -> tuple[np.ndarray, np.ndarray]:
    """Hand-made scan: car (raw 10, instance 1) at (10.2, 5.0), moving car (raw 252, instance 1, the
    same instance id: another object) at (-20.2, 7.0), a car point without instance, road points,
    and one voxel shared by 3 road and 1 car point."""
    car_a = box_points(10.2, 5.0, -1.0, 5, 3, 0.3)
    car_b = box_points(-20.2, 7.0, -1.0, 4, 4, 0.25)
    road = box_points(0.4, -10.4, -1.7, 6, 6, 1.0)
    lone_car = np.array([[30.1, -30.1, -1.0, 0.5]])
    # One s-voxel (0.2 x 0.2 x 0.1 m) with three road points and one car point.
    mixed = np.array([[5.02, 5.02, -1.68, 0.5], [5.05, 5.04, -1.68, 0.5],
                      [5.08, 5.06, -1.68, 0.5], [5.11, 5.09, -1.68, 0.5]])
    points = np.concatenate([car_a, car_b, road, lone_car, mixed]).astype(np.float32)
    labels = np.concatenate([
        pack_label(np.full(len(car_a), 10), np.full(len(car_a), 1)),
        pack_label(np.full(len(car_b), 252), np.full(len(car_b), 1)),
        pack_label(np.full(len(road), 40), np.zeros(len(road), int)),
        pack_label(np.array([10]), np.array([0])),
        pack_label(np.array([40, 40, 40, 10]), np.array([0, 0, 0, 7])),
    ])
    return points, labels


def test_targets_of_two_hand_made_cars() -> None:
    points, labels = _two_cars_scan()
    prep = preprocess(points, SMALL)
    assert prep.in_range.shape[0] == points.shape[0]
    t = kitti_targets(labels, prep, SMALL)
    n_a, n_b, n_road = 15, 16, 36

    # Three instances: car A, moving car B (same instance id 1, other class) and the mixed voxel's car.
    assert t.centroids.shape == (3, 2)
    by_key = {}
    for i in range(3):
        members = np.flatnonzero(t.point_instance == i)
        by_key[i] = members
    sets = sorted((tuple(v) for v in by_key.values()), key=len)
    assert [len(s) for s in sets] == [1, n_a, n_b]
    cents = {len(v): t.centroids[k] for k, v in by_key.items()}
    np.testing.assert_allclose(cents[n_a], [10.2, 5.0], atol=1e-5)
    np.testing.assert_allclose(cents[n_b], [-20.2, 7.0], atol=1e-5)
    np.testing.assert_allclose(cents[1], [5.11, 5.09], atol=1e-5)

    # Offsets: centroid - point on the instance points only; the instance-less car point is masked.
    mask = t.offset_mask
    assert mask.sum() == n_a + n_b + 1
    assert not mask[n_a + n_b:n_a + n_b + n_road + 1].any()  # road and the lone car
    for i in np.flatnonzero(mask):
        np.testing.assert_allclose(t.offsets[i], t.centroids[t.point_instance[i]] - points[i, :2], atol=1e-5)
    assert np.all(t.offsets[~mask] == 0)

    # Heatmap: exactly 1 at the cell holding each centroid, below 1 elsewhere, Gaussian by brute force.
    cell = SMALL.bev_cell[0]
    lo = SMALL.range_min[0]
    peak_cells = set()
    for c in t.centroids:
        ij = (int((c[0] - lo) // cell), int((c[1] - lo) // cell))
        peak_cells.add(ij)
    for row, (_b, ix, iy) in enumerate(prep.bev_coords):
        if (ix, iy) in peak_cells:
            assert t.heatmap[row] == 1.0
            continue
        d2 = [((ix + 0.5) - (c[0] - lo) / cell) ** 2 + ((iy + 0.5) - (c[1] - lo) / cell) ** 2 for c in t.centroids]
        assert t.heatmap[row] == pytest.approx(max(math.exp(-d / 2.0) for d in d2), rel=1e-5, abs=1e-7)
        assert t.heatmap[row] < 1.0
    assert {tuple(prep.bev_coords[r, 1:]) for r in t.peak_cells} == peak_cells

    # Soft labels sum to 1 on labelled voxels; the mixed voxel is 3/4 road, 1/4 car at every scale.
    for i, k in enumerate(block_scale_indices(SMALL)):
        soft, vm = t.voxel_soft[i], t.voxel_mask[i]
        np.testing.assert_allclose(soft[vm].sum(1), 1.0, rtol=1e-6)
        assert np.all(soft[~vm] == 0)
        v = prep.feeds[point_to_voxel(k)][-1]
        if k == 0:
            assert soft[v, 8] == pytest.approx(0.75) and soft[v, 0] == pytest.approx(0.25)


def test_peak_moves_onto_the_object_when_the_centroid_cell_is_empty() -> None:
    # One instance in two clusters 4 m apart: its centroid cell (between them) holds no point.
    left = box_points(-2.0 + 0.4, 0.4, -1.0, 2, 2, 0.1)
    right = box_points(2.0 + 0.4, 0.4, -1.0, 2, 2, 0.1)
    points = np.concatenate([left, right[:3]]).astype(np.float32)  # 4 + 3 points
    labels = pack_label(np.full(7, 30), np.full(7, 5))  # person, instance 5
    prep = preprocess(points, SMALL)
    t = kitti_targets(labels, prep, SMALL)
    c = t.centroids[0]
    np.testing.assert_allclose(c, points[:, :2].mean(0), atol=1e-5)
    lo, cell = SMALL.range_min[0], SMALL.bev_cell[0]
    centre_cells = [((ix + 0.5) * cell + lo, (iy + 0.5) * cell + lo) for _, ix, iy in prep.bev_coords]
    d = [math.hypot(x - c[0], y - c[1]) for x, y in centre_cells]
    assert int(np.argmin(d)) == t.peak_cells[0]
    assert t.heatmap[t.peak_cells[0]] == 1.0
    assert np.sum(t.heatmap == 1.0) == 1


def test_targets_match_brute_force_on_a_synthetic_batch() -> None:
    samples = [tiny_sample(5, stride=64), tiny_sample(6, stride=64)]
    batch = make_batch(samples, SMALL)
    prep, t = batch.prepared, batch.targets
    labels_all = np.concatenate([s.semantic for s in samples])
    keys_all = np.concatenate([s.instance for s in samples])
    bidx = np.concatenate([np.full(len(s.semantic), i) for i, s in enumerate(samples)])
    pts = np.concatenate([s.points for s in samples])[prep.in_range]
    sem = labels_all[prep.in_range]
    np.testing.assert_array_equal(t.semantic, sem)

    # Soft labels: voxels from the raw coordinates, counts in a dict.
    lo = np.asarray(SMALL.range_min)
    vs = np.asarray(SMALL.voxel_size)
    for i, k in enumerate(block_scale_indices(SMALL)):
        scale = SMALL.scales[k]
        rows = {tuple(c): r for r, c in enumerate(prep.voxel_coords[k].tolist())}
        counts: dict[int, np.ndarray] = {}
        for p, b, s in zip(pts, bidx[prep.in_range], sem):
            if s == 0:
                continue
            fine = np.floor((p[:3].astype(np.float64) - lo) / vs).astype(int)
            r = rows[(int(b), *(fine // scale).tolist())]
            counts.setdefault(r, np.zeros(SMALL.num_classes))[s - 1] += 1
        want = np.zeros_like(t.voxel_soft[i])
        for r, c in counts.items():
            want[r] = c / c.sum()
        np.testing.assert_allclose(t.voxel_soft[i], want, rtol=1e-6, atol=1e-7)
        assert set(np.flatnonzero(t.voxel_mask[i])) == set(counts)

    # Instances and heatmap by loops.
    things = set(SMALL.thing_classes)
    groups: dict[tuple[int, int], list[int]] = {}
    keys = keys_all[prep.in_range]
    for j, (s, key, b) in enumerate(zip(sem, keys, prep.batch)):
        if s in things and key >= 0:
            groups.setdefault((int(b), int(key)), []).append(j)
    assert len(groups) == t.centroids.shape[0] >= 4  # enough instances for the loops to mean something
    cents = {g: pts[m, :2].astype(np.float64).mean(0) for g, m in groups.items()}
    for g, members in groups.items():
        inst = t.point_instance[members[0]]
        assert np.all(t.point_instance[members] == inst)
        np.testing.assert_allclose(t.centroids[inst], cents[g], atol=1e-4)
    cell = SMALL.bev_cell[0]
    for row, (b, ix, iy) in enumerate(prep.bev_coords):
        if row in set(t.peak_cells.tolist()):
            assert t.heatmap[row] == 1.0
            continue
        vals = [math.exp(-(((ix + 0.5) - (c[0] - lo[0]) / cell) ** 2 + ((iy + 0.5) - (c[1] - lo[1]) / cell) ** 2) / 2)
                for (gb, _), c in cents.items() if gb == b]
        assert t.heatmap[row] == pytest.approx(max(vals, default=0.0), rel=1e-5, abs=1e-7)


def test_build_targets_rejects_mismatched_labels() -> None:
    points, labels = _two_cars_scan()
    prep = preprocess(points, SMALL)
    with pytest.raises(ValueError, match="labels cover 3 points"):
        build_targets(np.zeros(3, np.int64), np.zeros(3, np.int64), prep, SMALL)
    with pytest.raises(ValueError, match="learning ids must lie in 0..19"):
        build_targets(np.full(len(points), 20), np.zeros(len(points), np.int64), prep, SMALL)


# ------------------------------------------------------------------------------------------------
# Augmentation and batching
# ------------------------------------------------------------------------------------------------
def test_flips_and_rotation_do_what_they_claim() -> None:
    pts = np.array([[1.0, 2.0, -1.0, 0.3], [-3.0, 0.5, 0.2, 0.9]], np.float32)
    np.testing.assert_allclose(apply_augmentation(pts, Augmentation(flip_x=True))[:, :2], [[-1, 2], [3, 0.5]])
    np.testing.assert_allclose(apply_augmentation(pts, Augmentation(flip_y=True))[:, :2], [[1, -2], [-3, -0.5]])
    np.testing.assert_allclose(apply_augmentation(pts, Augmentation(flip_xy=True))[:, :2], [[-1, -2], [3, -0.5]])
    rot = apply_augmentation(pts, Augmentation(angle=math.pi / 2))
    np.testing.assert_allclose(rot[:, :2], [[-2, 1], [-0.5, -3]], atol=1e-6)
    both = apply_augmentation(pts, Augmentation(angle=math.pi / 2, flip_x=True))  # rotate, then flip
    np.testing.assert_allclose(both[:, :2], [[2, 1], [0.5, -3]], atol=1e-6)
    for out in (rot, both):
        np.testing.assert_array_equal(out[:, 2:], pts[:, 2:])


def test_random_augmentation_draws_each_part_independently() -> None:
    rng = np.random.default_rng(7)
    draws = [random_augmentation(rng) for _ in range(4000)]
    flags = np.array([[d.angle != 0.0, d.flip_x, d.flip_y, d.flip_xy] for d in draws], float)
    assert np.all(np.abs(flags.mean(0) - 0.5) < 0.03)
    assert abs(np.mean(flags[:, 1] * flags[:, 2]) - 0.25) < 0.03
    assert abs(np.mean(flags[:, 0] * flags[:, 3]) - 0.25) < 0.03
    angles = np.array([d.angle for d in draws if d.angle != 0.0])
    assert angles.min() >= -math.pi and angles.max() <= math.pi
    assert np.all(np.abs(np.histogram(angles, bins=4, range=(-math.pi, math.pi))[0] / len(angles) - 0.25) < 0.04)


def test_augmented_batches_keep_labels_aligned() -> None:
    sample = tiny_sample(8, radius=30.0)  # inside the range after any rotation: nothing is cropped
    src = MemorySource([sample])
    plain = BatchDataset(src, [[0]], SMALL, epoch=0, seed=0, augment=False)[0]
    checked = 0
    for epoch in range(8):
        aug = random_augmentation(np.random.default_rng((0, epoch, 0)))
        if aug == Augmentation():
            continue
        ds = BatchDataset(src, [[0]], SMALL, epoch=epoch, seed=0, augment=True)
        moved = ds.sample(0)
        np.testing.assert_allclose(moved.points[:, :2], sample.points[:, :2].astype(np.float64) @ aug.matrix().T,
                                   atol=1e-4)
        np.testing.assert_array_equal(moved.points[:, 2:], sample.points[:, 2:])
        np.testing.assert_array_equal(moved.semantic, sample.semantic)
        batch = ds[0]
        np.testing.assert_array_equal(batch.prepared.in_range, plain.prepared.in_range)
        np.testing.assert_array_equal(batch.targets.semantic, plain.targets.semantic)
        np.testing.assert_array_equal(batch.targets.offset_mask, plain.targets.offset_mask)
        np.testing.assert_array_equal(batch.targets.point_instance, plain.targets.point_instance)
        # Centroids are means of points, offsets differences of points: both move with the points.
        m = aug.matrix().T
        np.testing.assert_allclose(batch.targets.centroids, plain.targets.centroids @ m, atol=1e-4)
        np.testing.assert_allclose(batch.targets.offsets, plain.targets.offsets @ m, atol=1e-4)
        checked += 1
    assert checked >= 4 and plain.targets.offset_mask.sum() > 0


def test_epoch_batches_shard_like_a_distributed_sampler() -> None:
    n, world, bs = 11, 3, 2
    shards = [epoch_batches(n, epoch=4, seed=9, batch_size=bs, rank=r, world_size=world) for r in range(world)]
    assert {len(s) for s in shards} == {steps_per_epoch(n, bs, world)} == {2}
    flat = [i for s in shards for b in s for i in b]
    assert len(flat) == math.ceil(n / world) * world and set(flat) == set(range(n))
    # Only the wrap-around padding repeats a sample.
    assert len(flat) - len(set(flat)) == math.ceil(n / world) * world - n
    assert shards == [epoch_batches(n, epoch=4, seed=9, batch_size=bs, rank=r, world_size=world) for r in range(world)]
    assert epoch_batches(n, epoch=5, seed=9, batch_size=bs) != epoch_batches(n, epoch=4, seed=9, batch_size=bs)


def test_sources_read_kitti_and_nuscenes(tmp_path: Path) -> None:
    root = write_tiny_tree(tmp_path / "kitti", {"00": [11, 12], "08": [13]})
    src = KittiSource(root, "train")
    assert len(src) == 2
    s = src[1]
    pts, labels = tiny_arrays(12, 32, 20.0)
    np.testing.assert_array_equal(s.points, pts)
    sem, key = instance_keys_kitti(labels)
    np.testing.assert_array_equal(s.semantic, sem)
    np.testing.assert_array_equal(s.instance, key)

    # nuScenes: a pcd.bin (5 columns, intensity 0..255) and a panoptic .npz, listed in a text file.
    nus = tmp_path / "nus"
    pcd = np.array([[1, 2, -1, 255, 0], [3, 4, -1, 51, 1], [5, 6, -1, 0, 2]], np.float32)
    write_bin(nus / "samples" / "a.pcd.bin", pcd, columns=5)
    np.savez(nus / "a_panoptic.npz", data=np.array([17 * 1000 + 3, 24 * 1000, 0], np.uint16))
    (nus / "train.txt").write_text("# pairs\n\nsamples/a.pcd.bin a_panoptic.npz\n")
    ns = NuScenesSource(nus / "train.txt")
    n0 = ns[0]
    np.testing.assert_allclose(n0.points[:, 3], [255.0, 51.0, 0.0])  # raw; the config scales it
    np.testing.assert_array_equal(n0.semantic, [4, 11, 0])  # car, driveable surface, ignored
    np.testing.assert_array_equal(n0.instance, [(4 << 16) | 3, -1, -1])
    (nus / "bad.txt").write_text("samples/a.pcd.bin\n")
    with pytest.raises(ValueError, match=r"bad\.txt:1: expected 'PCD_PATH PANOPTIC_PATH', got 1 fields"):
        NuScenesSource(nus / "bad.txt")


# ------------------------------------------------------------------------------------------------
# Optimisation, resume, DDP
# ------------------------------------------------------------------------------------------------
def test_a_few_steps_on_one_batch_reduce_the_loss() -> None:
    torch.set_num_threads(1)
    batch = make_batch([tiny_sample(1), tiny_sample(2)], SMALL)
    torch.manual_seed(0)
    model = ScanModel(SMALL)
    opt = torch.optim.Adam(model.parameters(), lr=0.003)
    losses = [train_step(model, opt, batch, torch.device("cpu")) for _ in range(8)]
    first, last = losses[0], losses[-1]
    assert float(last["loss"]) < 0.85 * float(first["loss"])
    for term in ("heatmap", "offset", "semantic", "voxel"):
        assert float(last[term]) < float(first[term])


def _state(run: Path) -> dict[str, torch.Tensor]:
    return load_training_checkpoint(run / "checkpoint.pt")["model"]


def _tiny_config() -> ScanConfig:
    # Redraw the attention's random features every 3 calls (2 per step): a resume must restore the schedule.
    return SMALL.replace(attn_redraw_interval=3)


def test_resume_gives_bitwise_the_same_parameters(tmp_path: Path) -> None:
    torch.set_num_threads(1)
    src = MemorySource([tiny_sample(s, stride=64) for s in (21, 22, 23)])
    cfg = _tiny_config()
    settings = TrainSettings(epochs=2, batch_size=2, seed=3, threads=1, checkpoint_every=100)  # 2 steps/epoch
    full = train(cfg, settings, src, tmp_path / "full")
    assert full.step == full.total_steps == 4
    part = train(cfg, settings, src, tmp_path / "part", stop_after=1)
    assert part.step == 1
    assert load_training_checkpoint(tmp_path / "part" / "checkpoint.pt")["step"] == 1
    # A record written after the checkpoint (as by an interrupted run) is dropped on resume.
    with open(tmp_path / "part" / "metrics.jsonl", "a") as f:
        f.write(json.dumps({"type": "train", "step": 2, "loss": -1.0}) + "\n")
    done = train(cfg, settings, src, tmp_path / "part", resume=True)
    assert done.step == 4
    a, b = _state(tmp_path / "full"), _state(tmp_path / "part")
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k
    ca = load_training_checkpoint(tmp_path / "full" / "checkpoint.pt")
    cb = load_training_checkpoint(tmp_path / "part" / "checkpoint.pt")
    assert ca["attention"]["train_steps"] == cb["attention"]["train_steps"] == 4
    ra = [json.loads(line) for line in (tmp_path / "full" / "metrics.jsonl").read_text().splitlines()]
    rb = [json.loads(line) for line in (tmp_path / "part" / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rb] == [1, 2, 3, 4]
    assert [r["loss"] for r in ra] == [r["loss"] for r in rb]
    assert [r["lr"] for r in ra] == [r["lr"] for r in rb]
    with pytest.raises(ValueError, match="batch_size: checkpoint 2, now 1"):
        train(cfg, TrainSettings(epochs=2, batch_size=1, seed=3, threads=1), src, tmp_path / "part", resume=True)
    with pytest.raises(FileExistsError, match="a run already exists"):
        train(cfg, settings, src, tmp_path / "full")


def test_training_follows_the_papers_one_cycle_schedule(tmp_path: Path) -> None:
    torch.set_num_threads(1)
    src = MemorySource([tiny_sample(24, stride=128)])
    res = train(SMALL, TrainSettings(epochs=10, batch_size=1, seed=0, threads=1), src, tmp_path / "run")
    assert res.total_steps == 10  # one step per epoch
    lrs = [json.loads(line)["lr"] for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert lrs[0] == pytest.approx(0.003)  # initial lr 0.003 ...
    assert max(lrs) == pytest.approx(0.03) and int(np.argmax(lrs)) == 3  # ... tenfold at 40 % ...
    assert all(a > b for a, b in zip(lrs[3:], lrs[4:])) and lrs[-1] < 0.003  # ... then decaying


def _ddp_worker(rank: int, world: int, out: str) -> None:
    """Spawned process: join a 2-rank gloo group, train 2 steps on its shard, save its final parameters."""
    import torch.distributed as dist

    torch.set_num_threads(1)
    # A file store, not a TCP port picked beforehand: nothing else on a busy machine can take it.
    dist.init_process_group("gloo", init_method=f"file://{out}/store", rank=rank, world_size=world)
    try:
        src = MemorySource([tiny_sample(s, stride=64) for s in (31, 32, 33, 34)])
        settings = TrainSettings(epochs=1, batch_size=1, seed=5, threads=1)  # 2 steps per rank
        result = train(_tiny_config(), settings, src, Path(out) / "run")
        torch.save(result.model.state_dict(), Path(out) / f"rank{rank}.pt")
    finally:
        dist.destroy_process_group()


def test_two_cpu_ranks_keep_identical_parameters(tmp_path: Path) -> None:
    import torch.multiprocessing as mp

    mp.spawn(_ddp_worker, args=(2, str(tmp_path)), nprocs=2, join=True)
    s0 = torch.load(tmp_path / "rank0.pt")
    s1 = torch.load(tmp_path / "rank1.pt")
    torch.manual_seed(5)
    init = ScanModel(_tiny_config()).state_dict()
    changed = 0
    for k in s0:
        assert torch.equal(s0[k], s1[k]), k
        changed += not torch.equal(s0[k], init[k])
    assert changed > len(s0) // 2
    records = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in records] == [1, 2]  # rank 0 alone writes
    ckpt = load_training_checkpoint(tmp_path / "run" / "checkpoint.pt")
    assert ckpt["world_size"] == 2
    for k in s0:
        assert torch.equal(ckpt["model"][k], s0[k]), k


def test_torchrun_cli_two_ranks(tmp_path: Path) -> None:
    """torchrun, 2 CPU ranks. Robust on a loaded machine: --standalone lets torchrun bind a free port
    itself (a port chosen here and closed again can be taken by another job before torchrun binds
    it), and scan-train leaves the group with a barrier, so no rank exits under another's gloo."""
    root = write_tiny_tree(tmp_path / "data", {"00": [41, 42, 43, 44]})
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2",
           "-m", "scan.train_cli", "--data", str(root), "--split", "train",
           "--config", "small", "--epochs", "1", "--batch-size", "1", "--out", str(tmp_path / "run"),
           "--threads", "1"]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=REPO)
    assert res.returncode == 0, res.stderr[-3000:]
    records = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in records] == [1, 2]
    assert load_training_checkpoint(tmp_path / "run" / "checkpoint.pt")["world_size"] == 2


# ------------------------------------------------------------------------------------------------
# CLI and validation
# ------------------------------------------------------------------------------------------------
def test_cli_trains_two_steps_and_writes_the_run(tmp_path: Path) -> None:
    from scan.train_cli import main

    root = write_tiny_tree(tmp_path / "data", {"00": [51, 52, 53], "08": [54]})
    run = tmp_path / "run"
    args = ["--data", str(root), "--split", "train", "--val-split", "valid", "--config", "small",
            "--epochs", "1", "--batch-size", "2", "--out", str(run), "--threads", "1", "--seed", "1",
            "--sigma", "1.5"]  # the option's older spelling of --heatmap-sigma
    res = CliRunner().invoke(main, args, catch_exceptions=False)
    assert res.exit_code == 0, res.output
    assert "done: step 2/2" in res.output
    recs = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    train_recs = [r for r in recs if r["type"] == "train"]
    assert [r["step"] for r in train_recs] == [1, 2]
    for r in train_recs:
        assert set(LOSS_TERMS) | {"step", "lr", "seconds", "epoch"} <= set(r)
        assert math.isfinite(r["loss"]) and r["seconds"] > 0
    val = [r for r in recs if r["type"] == "val"]
    assert len(val) == 1 and 0.0 <= val[0]["pq"] <= 1.0 and val[0]["scans"] == 1
    cfg = json.loads((run / "config.json").read_text())
    assert ScanConfig.from_dict(cfg["model"]) == SMALL
    assert cfg["train"]["batch_size"] == 2 and cfg["data"]["frames"] == 3 and cfg["train"]["heatmap_sigma"] == 1.5
    ckpt = load_training_checkpoint(run / "checkpoint.pt")
    assert ckpt["step"] == 2 and ckpt["epoch"] == 1
    # The one loader rebuilds the trained model: the checkpoint's config and every weight, in eval mode.
    model = load_model(run / "checkpoint.pt")
    assert not model.training and model.config == SMALL
    got = model.state_dict()
    assert set(got) == set(ckpt["model"]) and all(torch.equal(got[k], ckpt["model"][k]) for k in got)

    # Resuming a finished run does nothing, also from the config.json of an older run (without the
    # settings added since: they take their defaults); its stored sigma is used (the default would
    # differ from the checkpoint's and be refused). Resuming with another batch size is refused.
    old = {k: v for k, v in cfg["train"].items() if k not in ("randomise", "init_weights", "val_max_scans")}
    (run / "config.json").write_text(json.dumps({**cfg, "train": old}))
    again = CliRunner().invoke(main, ["--out", str(run), "--resume", "--threads", "1"])
    assert again.exit_code == 0, again.output
    assert "done: step 2/2" in again.output
    bad = CliRunner().invoke(main, ["--out", str(run), "--resume", "--batch-size", "1"])
    assert bad.exit_code != 0 and "batch_size: checkpoint 2, now 1" in bad.output
    missing = CliRunner().invoke(main, ["--data", str(root), "--split", "test", "--out", str(tmp_path / "r2")])
    assert missing.exit_code != 0 and "no scans found" in missing.output


def test_cli_passive_wait_sets_the_openmp_policy_before_torch_loads(tmp_path: Path) -> None:
    """Importing scan.train_cli loads no torch, so --passive-wait can still set OMP_WAIT_POLICY."""
    root = write_tiny_tree(tmp_path / "data", {"00": [71]})
    code = (
        "import os, sys\n"
        "from scan.train_cli import main\n"
        "assert 'torch' not in sys.modules\n"
        "args = ['--data', sys.argv[1], '--split', 'train', '--config', 'small', '--epochs', '1',\n"
        "        '--batch-size', '1', '--threads', '1', '--max-steps', '1']\n"
        "main(args + ['--out', sys.argv[2] + '/a'], standalone_mode=False)\n"
        "print('default', os.environ.get('OMP_WAIT_POLICY'))\n"
        "main(args + ['--out', sys.argv[2] + '/b', '--passive-wait'], standalone_mode=False)\n"
        "print('passive', os.environ.get('OMP_WAIT_POLICY'))\n")
    env = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
    res = subprocess.run([sys.executable, "-c", code, str(root), str(tmp_path)], capture_output=True,
                         text=True, timeout=300, cwd=REPO, env=env)
    assert res.returncode == 0, res.stderr[-3000:]
    assert "default None" in res.stdout and "passive PASSIVE" in res.stdout
    # The second run's torch was already loaded: the flag says it cannot apply.
    assert "torch is already imported" in res.stderr


def test_validate_gives_fractions_and_restores_training_mode() -> None:
    # The figures themselves are checked against hand-worked cases in test_train_paths.py.
    torch.manual_seed(0)
    model = ScanModel(SMALL)
    res = validate(model, MemorySource([tiny_sample(61, stride=64)]), SMALL, torch.device("cpu"))
    assert res["scans"] == 1
    for k in ("pq", "miou", "sq", "rq"):
        assert 0.0 <= res[k] <= 1.0
    assert res["val_heatmap"] > 0 and model.training


def test_scans_of_a_batch_do_not_see_each_other() -> None:
    from scan.data import feeds_and_targets_to_torch

    a, b = tiny_sample(71, stride=64), tiny_sample(72, stride=64)
    torch.manual_seed(0)
    model = ScanModel(SMALL).eval()  # eval: BatchNorm uses running statistics, not the batch's
    with torch.no_grad():
        both_feeds, _ = feeds_and_targets_to_torch(make_batch([a, b], SMALL))
        alone_feeds, _ = feeds_and_targets_to_torch(make_batch([a], SMALL))
        assert "attn_batch" in both_feeds and "attn_batch" not in alone_feeds
        both, alone = model(both_feeds), model(alone_feeds)
    n = alone["semantic_logits"].shape[0]
    # Rounding only (4e-8 here; 1.3e-4 when the attention keys' stabiliser was the batch's max).
    torch.testing.assert_close(both["semantic_logits"][:n], alone["semantic_logits"], rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(both["offsets"][:n], alone["offsets"], rtol=1e-5, atol=1e-5)
