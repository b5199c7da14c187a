"""Training-time sensor domain randomisation (scan.data) and fine-tuning from shipped weights."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from scan.data import (
    BatchDataset,
    MemorySource,
    Sample,
    SensorRandomisation,
    apply_sensor_randomisation,
    random_sensor_randomisation,
)
from scan.runtime.config import ScanConfig

MODELS = Path(__file__).resolve().parents[1] / "models"


def _sample(n: int = 5000, seed: int = 0) -> Sample:
    rng = np.random.default_rng(seed)
    pts = np.empty((n, 4), np.float32)
    pts[:, 0] = rng.uniform(-40, 40, n)
    pts[:, 1] = rng.uniform(-40, 40, n)
    pts[:, 2] = rng.uniform(-1.8, 1.0, n)
    pts[:, 3] = rng.uniform(0, 1, n)
    # Labels that encode the point itself, so alignment can be checked after points are dropped.
    semantic = np.arange(n, dtype=np.int64) % 19 + 1
    instance = np.arange(n, dtype=np.int64)
    return Sample(pts, semantic, instance, "t")


def test_labels_stay_aligned_with_the_points_kept() -> None:
    s = _sample()
    r = SensorRandomisation(point_dropout=0.2, thinning=0.5, intensity_dropout=0.1)
    out = apply_sensor_randomisation(s, r, np.random.default_rng(1))
    assert 0.5 * len(s.points) < len(out.points) < 0.9 * len(s.points)
    # instance = original index: each kept point still carries its own labels and coordinates.
    np.testing.assert_array_equal(out.points[:, :3], s.points[out.instance, :3])
    np.testing.assert_array_equal(out.semantic, s.semantic[out.instance])
    assert np.all(np.diff(out.instance) > 0)  # order kept


def test_thinning_removes_far_points_more_than_near_ones() -> None:
    s = _sample(20000)
    out = apply_sensor_randomisation(s, SensorRandomisation(thinning=0.6), np.random.default_rng(2))
    r_in = np.hypot(s.points[:, 0], s.points[:, 1])
    r_out = np.hypot(out.points[:, 0], out.points[:, 1])
    kept_near = np.sum(r_out < 10) / np.sum(r_in < 10)
    kept_far = np.sum(r_out > 45) / np.sum(r_in > 45)
    assert kept_near > 0.85 and kept_far < 0.55


def test_intensity_transforms_match_a_hand_computation() -> None:
    s = _sample(100)
    out = apply_sensor_randomisation(s, SensorRandomisation(intensity_gain=1.3, intensity_gamma=0.8),
                                     np.random.default_rng(0))
    expected = np.clip(s.points[:, 3].astype(np.float64) ** 0.8 * 1.3, 0, 1)
    np.testing.assert_allclose(out.points[:, 3], expected, rtol=1e-6)
    np.testing.assert_array_equal(out.points[:, :3], s.points[:, :3])
    zero = apply_sensor_randomisation(s, SensorRandomisation(zero_intensity=True), np.random.default_rng(0))
    assert np.all(zero.points[:, 3] == 0) and len(zero.points) == len(s.points)


def test_raw_0_255_intensities_are_randomised_in_model_units() -> None:
    """nuScenes keeps 0..255 in the sample (pre-processing applies intensity_unit = 1/255): the
    randomisation works in [0, 1] and stores 0..255 back, so no intensity collapses to 1."""
    s = _sample(100)
    raw = Sample(np.concatenate([s.points[:, :3], s.points[:, 3:4] * 255], axis=1).astype(np.float32),
                 s.semantic, s.instance, "raw")
    r = SensorRandomisation(intensity_gain=1.3, intensity_gamma=0.8)
    out = apply_sensor_randomisation(raw, r, np.random.default_rng(0), unit=1 / 255)
    expected = apply_sensor_randomisation(s, r, np.random.default_rng(0)).points[:, 3] * 255
    np.testing.assert_allclose(out.points[:, 3], expected, rtol=1e-5, atol=1e-3)
    assert out.points[:, 3].max() > 1.5


def test_tilt_and_height_move_the_scan_rigidly() -> None:
    s = _sample(200)
    r = SensorRandomisation(tilt=(math.radians(1.0), math.radians(-0.5)), dz=0.1)
    out = apply_sensor_randomisation(s, r, np.random.default_rng(0))
    d_in = np.linalg.norm(s.points[:50, :3] - s.points[50:100, :3], axis=1)
    d_out = np.linalg.norm(out.points[:50, :3] - out.points[50:100, :3], axis=1)
    np.testing.assert_allclose(d_out, d_in, atol=1e-4)  # distances kept: a rigid motion
    assert not np.allclose(out.points[:, 2], s.points[:, 2] + 0.1, atol=1e-3)  # tilted, not only lifted
    lifted = apply_sensor_randomisation(s, SensorRandomisation(dz=0.1), np.random.default_rng(0))
    np.testing.assert_allclose(lifted.points[:, 2], s.points[:, 2] + 0.1, atol=1e-6)
    np.testing.assert_array_equal(lifted.points[:, :2], s.points[:, :2])


def test_random_draws_cover_the_ranges_and_are_deterministic() -> None:
    draws = [random_sensor_randomisation(np.random.default_rng(i)) for i in range(400)]
    assert 0.13 < np.mean([d.zero_intensity for d in draws]) < 0.27
    scales = [d.intensity_gain for d in draws]
    assert min(scales) < 0.75 and max(scales) > 1.35
    assert random_sensor_randomisation(np.random.default_rng(7)) == random_sensor_randomisation(
        np.random.default_rng(7))


def test_batch_dataset_randomises_each_sample_reproducibly() -> None:
    src = MemorySource([_sample(3000, 0), _sample(3000, 1)])
    cfg = ScanConfig.small()
    a = BatchDataset(src, [[0, 1]], cfg, epoch=3, seed=5, augment=True, randomise=True)
    b = BatchDataset(src, [[0, 1]], cfg, epoch=3, seed=5, augment=True, randomise=True)
    plain = BatchDataset(src, [[0, 1]], cfg, epoch=3, seed=5, augment=True, randomise=False)
    for i in (0, 1):
        sa, sb = a.sample(i), b.sample(i)
        np.testing.assert_array_equal(sa.points, sb.points)
        np.testing.assert_array_equal(sa.semantic, sb.semantic)
    assert any(not np.array_equal(a.sample(i).points, plain.sample(i).points) for i in (0, 1))


def test_init_weights_loads_the_shipped_weights_and_rejects_a_misfit(tmp_path) -> None:
    torch = pytest.importorskip("torch")
    from scan.model import ScanModel
    from scan.train import load_init_weights

    weights = MODELS / "scan_default.pt"
    model = ScanModel(ScanConfig.small())
    load_init_weights(model, weights)
    ref = torch.load(weights, map_location="cpu", weights_only=True)["model"]
    for k, v in model.state_dict().items():
        assert torch.equal(v, ref[k]), k
    with pytest.raises(ValueError, match="do not fit"):
        load_init_weights(ScanModel(ScanConfig.paper()), weights)
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a torch file")
    with pytest.raises(ValueError, match="bad.pt"):
        load_init_weights(model, bad)


def test_fine_tuning_with_randomisation_resumes_exactly(tmp_path) -> None:
    """--init-weights + --randomise: the run starts from the given weights, and an interrupted run
    resumed from its checkpoint ends bit for bit where the uninterrupted one does."""
    torch = pytest.importorskip("torch")
    from scan.synth import generate_scan
    from scan.targets import instance_keys_kitti
    from scan.train import TrainSettings, train
    from scan.checkpoint import load_training_checkpoint

    torch.set_num_threads(1)
    samples = []
    for seed in (31, 32):
        s = generate_scan(seed)
        keep = np.flatnonzero(np.hypot(s.points[:, 0], s.points[:, 1]) < 15)[::48]
        sem, key = instance_keys_kitti(s.labels[keep])
        samples.append(Sample(np.ascontiguousarray(s.points[keep]), sem, key, f"synth-{seed}"))
    src = MemorySource(samples)
    settings = TrainSettings(epochs=2, batch_size=1, seed=4, threads=1, lr=1e-4, randomise=True,
                             init_weights=str(MODELS / "scan_default.pt"))
    cfg = ScanConfig.small()
    first = train(cfg, TrainSettings(**{**settings.to_dict(), "epochs": 1, "max_steps": 1}), src, tmp_path / "one")
    ref = torch.load(MODELS / "scan_default.pt", map_location="cpu", weights_only=True)["model"]
    moved = [float((v.detach() - ref[k]).abs().max()) for k, v in first.model.named_parameters()]
    assert 0 < max(moved) < 0.05  # one small step away from the shipped weights, not a random init
    full = train(cfg, settings, src, tmp_path / "full")
    train(cfg, settings, src, tmp_path / "part", stop_after=1)
    done = train(cfg, settings, src, tmp_path / "part", resume=True)
    assert done.step == full.step == 4
    a = load_training_checkpoint(tmp_path / "full" / "checkpoint.pt")["model"]
    b = load_training_checkpoint(tmp_path / "part" / "checkpoint.pt")["model"]
    for k in a:
        assert torch.equal(a[k], b[k]), k
    # A full training checkpoint (optimiser and RNG state) starts a run from its model weights too.
    from scan.model import ScanModel
    from scan.train import load_init_weights

    model = ScanModel(cfg)
    load_init_weights(model, tmp_path / "full" / "checkpoint.pt")
    for k, v in model.state_dict().items():
        assert torch.equal(v, a[k]), k
