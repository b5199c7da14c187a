"""One prepared GPU check, under 10 minutes on one GPU: training speed and the eager forward on CUDA.

1. ``scan-train --device cuda`` for a few steps of each preset on synthetic scans (``scan-synth``,
   sequence 00, batch size 2): seconds per step (median of the steps after the first, which pays
   for CUDA's start-up), from the run's ``metrics.jsonl``.
2. The torch eager forward of ``scan.model.ScanModel`` (random init, eval mode) on CUDA against the
   CPU, both presets, on one synthetic scan: median ms of each and the parity of every output
   (largest absolute difference, and the share of points whose argmax class differs).

It prints one JSON document (also written to ``--output``). ``--dry-run`` runs the same code on the
CPU with 2 steps, 2 scans and the small preset only, to check the script where no GPU is:

    python benchmarks/gpu_check.py -o gpu_check.json            # on the GPU machine
    python benchmarks/gpu_check.py --dry-run -o /tmp/dry.json     # anywhere
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from scan.model import ScanModel
from scan.runtime.config import ScanConfig
from scan.runtime.preprocess import preprocess
from scan.synth import generate_scan


def _bin(name: str) -> str:
    """A console script of this environment (beside its python)."""
    return str(Path(sys.executable).with_name(name))


def train_speed(data: Path, frames: int, preset: str, device: str, steps: int, work: Path) -> dict[str, Any]:
    """Seconds per ``scan-train`` step of ``preset`` on ``device`` (``steps`` steps of batch size 2
    over ``frames`` scans)."""
    run = work / f"train-{preset}-{device}"
    epochs = max(-(-steps * 2 // frames), 1)
    cmd = [_bin("scan-train"), "--data", str(data), "--split", "train", "--config", preset, "--batch-size", "2",
           "--max-steps", str(steps), "--epochs", str(epochs), "--device", device, "--log-every", "1",
           "--checkpoint-every", str(steps), "-o", str(run)]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        return {"preset": preset, "device": device, "error": proc.stderr.strip()[-2000:], "command": " ".join(cmd)}
    recs = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    steps_s = [r["seconds"] for r in recs if r.get("type") == "train"]
    data_s = [r["data_seconds"] for r in recs if r.get("type") == "train"]
    later = steps_s[1:] or steps_s
    return {"preset": preset, "device": device, "steps": len(steps_s), "seconds_per_step": statistics.median(later),
            "first_step_s": steps_s[0], "data_seconds_median": statistics.median(data_s[1:] or data_s),
            "all_steps_s": steps_s, "process_wall_s": wall, "command": " ".join(cmd)}


def _forward(model: ScanModel, feeds: dict[str, np.ndarray], device: torch.device, repeats: int) -> tuple[dict, float]:
    """Outputs (numpy, on the CPU) of the eager forward on ``device`` and its median ms."""
    model = model.to(device)
    inputs = {k: torch.from_numpy(v).to(device) for k, v in feeds.items()}
    times = []
    with torch.inference_mode():
        for _ in range(repeats + 1):  # the first run warms up (CUDA kernels, allocator)
            if device.type == "cuda":
                torch.cuda.synchronize()
            t0 = time.perf_counter()
            out = model(inputs)
            if device.type == "cuda":
                torch.cuda.synchronize()
            times.append((time.perf_counter() - t0) * 1e3)
    return {k: v.float().cpu().numpy() for k, v in out.items()}, statistics.median(times[1:])


def forward_parity(preset: str, device: str, repeats: int) -> dict[str, Any]:
    """The eager forward of ``preset`` on ``device`` against the CPU: times and output parity."""
    config = ScanConfig.preset(preset)
    torch.manual_seed(0)
    model = ScanModel(config).eval()
    feeds = preprocess(generate_scan(3).points, config).feeds
    cpu_out, cpu_ms = _forward(model, feeds, torch.device("cpu"), repeats)
    dev_out, dev_ms = _forward(model, feeds, torch.device(device), repeats)
    parity = {k: float(np.max(np.abs(cpu_out[k] - dev_out[k]))) if cpu_out[k].size else 0.0 for k in cpu_out}
    logits_cpu, logits_dev = cpu_out["semantic_logits"], dev_out["semantic_logits"]
    flipped = float(np.mean(logits_cpu.argmax(1) != logits_dev.argmax(1))) if logits_cpu.size else 0.0
    return {"preset": preset, "device": device, "cpu_ms": cpu_ms, "device_ms": dev_ms, "speedup": cpu_ms / dev_ms,
            "max_abs_diff": parity, "argmax_differs_share": flipped,
            "points": int(feeds["point_features"].shape[0]), "torch": torch.__version__}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dry-run", action="store_true", help="CPU only, 2 steps, 2 scans, small preset")
    parser.add_argument("--steps", type=int, default=6, help="scan-train steps per preset")
    parser.add_argument("--frames", type=int, default=8, help="synthetic training scans")
    parser.add_argument("--repeats", type=int, default=5, help="timed forwards per device")
    parser.add_argument("-o", "--output", type=Path, default=None)
    args = parser.parse_args()
    device = "cpu" if args.dry_run else "cuda"
    presets = ["small"] if args.dry_run else ["small", "paper"]
    steps, frames, repeats = (2, 2, 1) if args.dry_run else (args.steps, args.frames, args.repeats)
    if device == "cuda" and not torch.cuda.is_available():
        sys.exit("no CUDA device visible to torch: run with --dry-run to check the script on the CPU")
    doc: dict[str, Any] = {"device": torch.cuda.get_device_name(0) if device == "cuda" else "cpu (dry run)",
                           "torch": torch.__version__, "train": [], "forward": []}
    with tempfile.TemporaryDirectory(prefix="scan-gpu-check-") as tmp:
        work = Path(tmp)
        data = work / "synth"
        subprocess.run([_bin("scan-synth"), str(data), "--sequences", "00", "--frames", str(frames), "--seed", "1",
                        "-q"], check=True)
        for preset in presets:
            doc["train"].append(train_speed(data, frames, preset, device, steps, work))
            print(json.dumps(doc["train"][-1]), flush=True)
        for preset in presets:
            doc["forward"].append(forward_parity(preset, device, repeats))
            print(json.dumps(doc["forward"][-1]), flush=True)
    text = json.dumps(doc, indent=2)
    print(text)
    if args.output is not None:
        args.output.write_text(text + "\n")


if __name__ == "__main__":
    main()
