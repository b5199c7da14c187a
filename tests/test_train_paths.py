"""Training paths the loop claims and test_train.py does not reach.

Validation against a hand-worked case (perfect predictions score 1), data-loader workers with an
exact resume, nuScenes training from the command line, gradient clipping, the NaN-loss abort,
``--max-steps`` fitting the schedule, and a resume with another ``--config``.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from click.testing import CliRunner
from torch import nn

from scan.data import MemorySource, Sample, make_batch
from scan.runtime.config import ScanConfig
from scan.runtime.io import write_bin
from scan.train import TrainSettings, train, train_step, validate
from scan.checkpoint import load_training_checkpoint
from helpers import SMALL, box_points, tiny_sample, write_tiny_tree


@pytest.fixture(autouse=True)
def _one_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


class PerfectModel(nn.Module):
    """Returns one scan's ground truth as its prediction: one-hot logits, exact offsets, peak heatmap."""

    def __init__(self, sample, config: ScanConfig) -> None:
        super().__init__()
        t = make_batch([sample], config).targets
        logits = torch.full((t.semantic.shape[0], config.num_classes), -10.0)
        labelled = t.semantic > 0
        logits[np.flatnonzero(labelled), t.semantic[labelled] - 1] = 10.0
        heat = np.zeros_like(t.heatmap)
        heat[t.peak_cells] = 1.0
        self.out = {"semantic_logits": logits, "offsets": torch.from_numpy(t.offsets),
                    "heatmap": torch.from_numpy(heat)}

    def forward(self, feeds):
        return dict(self.out)


def _hand_made_scene() -> Sample:
    """Three cars and a person metres apart on a road, beside a building (learning ids, instance keys)."""
    parts = [(box_points(10.2, 5.0, -1.0, 6, 3, 0.3), 1, 1), (box_points(-20.2, 7.0, -1.0, 6, 3, 0.3), 1, 2),
             (box_points(3.0, -15.0, -1.0, 6, 3, 0.3), 1, 3), (box_points(-5.0, -4.0, -0.5, 3, 3, 0.1), 6, 4),
             (box_points(0.4, -0.4, -1.7, 12, 12, 1.0), 9, -1), (box_points(20.0, 20.0, 0.5, 8, 8, 0.5), 13, -1)]
    points = np.concatenate([p for p, _, _ in parts]).astype(np.float32)
    semantic = np.concatenate([np.full(len(p), c) for p, c, _ in parts]).astype(np.int64)
    key = np.concatenate([np.full(len(p), k) for p, _, k in parts]).astype(np.int64)
    return Sample(points, semantic, key, "hand-made")


def test_validate_scores_perfect_predictions_one() -> None:
    sample = _hand_made_scene()
    keep = SMALL.replace(min_instance_points=1, small_instance_points=0)  # the 18-point hand-made cars: keep all
    perfect = validate(PerfectModel(sample, SMALL), MemorySource([sample]), keep, torch.device("cpu"), min_points=1)
    # Averages over all 19 classes (8 things, 11 stuff); the 4 present ones score 1, the others 0.
    assert perfect["scans"] == 1
    assert perfect["pq"] == pytest.approx(4 / 19) and perfect["miou"] == pytest.approx(4 / 19)
    assert perfect["pq_things"] == pytest.approx(2 / 8) and perfect["pq_stuff"] == pytest.approx(2 / 11)
    # The first car (18 points) predicted as a truck: cars PQ 2 / (2 + 0.5) = 0.8, IoU 36 / 54;
    # trucks one false positive, PQ 0 and IoU 0.
    wrong = PerfectModel(sample, SMALL)
    logits = wrong.out["semantic_logits"]
    car_one = np.flatnonzero(logits[:, 0] > 0)[:18]
    logits[car_one, 0], logits[car_one, 3] = -10.0, 10.0
    res = validate(wrong, MemorySource([sample]), keep, torch.device("cpu"), min_points=1)
    assert res["pq"] == pytest.approx(3.8 / 19) and res["pq_things"] == pytest.approx(1.8 / 8)
    assert res["miou"] == pytest.approx((36 / 54 + 3) / 19)


def _params(run: Path) -> dict[str, torch.Tensor]:
    return load_training_checkpoint(run / "checkpoint.pt")["model"]


def test_loader_workers_resume_exactly(tmp_path: Path) -> None:
    """Batches built in a worker process give the in-process parameters, through an interruption too."""
    src = MemorySource([tiny_sample(s, stride=64) for s in (21, 22, 23)])
    base = dict(epochs=2, batch_size=2, seed=3, threads=1, checkpoint_every=100)
    inline = train(SMALL, TrainSettings(**base), src, tmp_path / "inline")
    workers = TrainSettings(**base, workers=1)
    train(SMALL, workers, src, tmp_path / "part", stop_after=1)
    done = train(SMALL, workers, src, tmp_path / "part", resume=True)
    assert done.step == inline.step == 4
    a, b = _params(tmp_path / "inline"), _params(tmp_path / "part")
    for k in a:
        assert torch.equal(a[k], b[k]), k


def test_max_steps_fits_the_one_cycle_schedule(tmp_path: Path) -> None:
    src = MemorySource([tiny_sample(24, stride=128)])
    res = train(SMALL, TrainSettings(epochs=10, batch_size=1, seed=0, threads=1, max_steps=5), src, tmp_path / "run")
    assert res.step == res.total_steps == 5
    lrs = [json.loads(line)["lr"] for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    # The whole cycle in the 5 steps: torch's own one-cycle schedule over 5 steps is the oracle.
    opt = torch.optim.SGD([torch.zeros(1, requires_grad=True)], lr=0.003)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=0.03, total_steps=5, div_factor=10.0, pct_start=0.4)
    want = []
    for _ in range(5):
        want.append(sched.get_last_lr()[0])
        opt.step()
        sched.step()
    assert lrs == pytest.approx(want)
    assert max(lrs) == pytest.approx(0.03) and lrs[-1] < 0.003 / 100


def test_gradient_clipping_bounds_the_global_norm() -> None:
    batch = make_batch([tiny_sample(1, stride=64)], SMALL)
    norms = {}
    for clip in (None, 1e-3):
        torch.manual_seed(0)
        from scan.model import ScanModel

        model = ScanModel(SMALL)
        train_step(model, torch.optim.SGD(model.parameters(), lr=0.0), batch, torch.device("cpu"), grad_clip=clip)
        norms[clip] = float(torch.linalg.vector_norm(
            torch.stack([torch.linalg.vector_norm(p.grad) for p in model.parameters() if p.grad is not None])))
    assert norms[None] > 1e-2
    assert norms[1e-3] == pytest.approx(1e-3, rel=1e-3)


def test_a_nan_loss_stops_training_with_a_checkpoint(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import scan.train as train_module

    real_step = train_module.train_step

    def nan_on_step_two(*args, **kwargs):
        losses = real_step(*args, **kwargs)
        calls.append(1)
        if len(calls) == 2:
            losses = {k: torch.tensor(float("nan")) for k in losses}
        return losses

    calls: list[int] = []
    monkeypatch.setattr(train_module, "train_step", nan_on_step_two)
    src = MemorySource([tiny_sample(s, stride=128) for s in (31, 32)])
    with pytest.raises(FloatingPointError, match="loss is nan at step 2"):
        train(SMALL, TrainSettings(epochs=3, batch_size=1, seed=0, threads=1), src, tmp_path / "run")
    assert load_training_checkpoint(tmp_path / "run" / "checkpoint.pt")["step"] == 2
    logged = [json.loads(line)["step"] for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert logged == [1]  # the NaN step is not logged as a result


def test_resume_with_another_config_is_refused(tmp_path: Path) -> None:
    from scan.train_cli import main

    root = write_tiny_tree(tmp_path / "data", {"00": [51]})
    run = tmp_path / "run"
    args = ["--data", str(root), "--split", "train", "--config", "small", "--epochs", "2", "--batch-size", "1",
            "--out", str(run), "--threads", "1", "--max-steps", "1"]
    assert CliRunner().invoke(main, args).exit_code == 0
    before = (run / "checkpoint.pt").read_bytes()
    res = CliRunner().invoke(main, ["--out", str(run), "--resume", "--config", "paper", "--threads", "1"])
    assert res.exit_code != 0 and "config" in res.output
    assert (run / "checkpoint.pt").read_bytes() == before


def _write_nuscenes(root: Path, split: str, seeds: list[int]) -> None:
    """Tiny synthetic scans in nuScenes' format: 5-column pcd.bin (intensity 0..255), panoptic .npz."""
    # SemanticKITTI learning id -> nuScenes general class (car, person, road, sidewalk, building, vegetation).
    general = {1: 17, 6: 2, 9: 24, 11: 26, 13: 28, 15: 30}
    lines = []
    for seed in seeds:
        s = tiny_sample(seed, stride=32)
        pts = np.column_stack([s.points[:, :3], np.round(s.points[:, 3] * 255), np.zeros(len(s.points))])
        write_bin(root / "samples" / f"{seed}.pcd.bin", pts.astype(np.float32), columns=5)
        cls = np.array([general.get(int(c), 0) for c in s.semantic])
        # The key is the SemanticKITTI label word: its instance id is the high 16 bits.
        inst = np.where((s.instance >= 0) & np.isin(cls, (17, 2)), (s.instance >> 16) % 1000, 0)
        np.savez(root / f"{seed}_panoptic.npz", data=(cls * 1000 + inst).astype(np.uint16))
        lines.append(f"samples/{seed}.pcd.bin {seed}_panoptic.npz")
    (root / f"{split}.txt").write_text("\n".join(lines) + "\n")


def test_nuscenes_training_end_to_end(tmp_path: Path) -> None:
    from scan.train_cli import main

    data = tmp_path / "nus"
    _write_nuscenes(data, "train", [81, 82])
    _write_nuscenes(data, "val", [83])
    run = tmp_path / "run"
    res = CliRunner().invoke(main, ["--dataset", "nuscenes", "--data", str(data), "--split", "train",
                                    "--val-split", "val", "--config", "small", "--epochs", "1", "--batch-size", "2",
                                    "--out", str(run), "--threads", "1"], catch_exceptions=False)
    assert res.exit_code == 0, res.output
    cfg = ScanConfig.from_dict(json.loads((run / "config.json").read_text())["model"])
    assert cfg.num_classes == 16 and cfg.intensity_unit == pytest.approx(1 / 255)
    recs = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in recs if r["type"] == "train"] == [1]
    assert np.isfinite(recs[0]["loss"])
    val = [r for r in recs if r["type"] == "val"]
    assert len(val) == 1 and val[0]["scans"] == 1
    assert load_training_checkpoint(run / "checkpoint.pt")["config"]["num_classes"] == 16


def test_instance_keys_of_the_nuscenes_writer_are_what_the_reader_returns(tmp_path: Path) -> None:
    """The writer above is what NuScenesSource reads: cars keep their instances, unknown classes drop."""
    from scan.data import NuScenesSource

    _write_nuscenes(tmp_path, "train", [88])  # a tiny scan with several cars in it
    s = NuScenesSource(tmp_path / "train.txt")[0]
    src = tiny_sample(88, stride=32)
    cars = src.semantic == 1
    assert cars.sum() > 20
    assert np.all(s.semantic[cars] == 4)  # challenge id of car
    assert np.all(s.instance[cars] >= 0)
    # The same cars, split the same way (the reader's keys need not equal the source's).
    pairs = np.unique(np.c_[src.instance[cars], s.instance[cars]], axis=0)
    n_cars = len(np.unique(src.instance[cars]))
    assert len(pairs) == n_cars == len(np.unique(s.instance[cars])) and n_cars >= 2
