"""``scan-infer`` on real-sensor input: formats by name, intensity checks, budgets, output hygiene."""

from __future__ import annotations

import re

import numpy as np
import pytest
from click.testing import CliRunner, Result

from scan.runtime.cli import main
from scan.runtime.io import read_label, write_bin


def run(*args: object) -> Result:
    return CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=False)


def five_columns(points: np.ndarray, seed: int = 0) -> np.ndarray:
    """A nuScenes-style float32[N, 5] sweep from an [N, 4] scan: intensity 0..255 whole, ring 0..31."""
    rng = np.random.default_rng(seed)
    out = np.zeros((points.shape[0], 5), np.float32)
    out[:, :3] = points[:, :3]
    out[:, 3] = np.round(points[:, 3] * 255)
    out[:, 4] = rng.integers(0, 32, points.shape[0])
    return out


@pytest.fixture(scope="module")
def sweep(tiny_scans) -> np.ndarray:
    """A tiny synthetic scan cut to a point count whose 5-column size also divides by 16 (N % 4 == 0)."""
    s = tiny_scans[0]
    return five_columns(s[: s.shape[0] // 4 * 4])


def test_nuscenes_pcd_bin_gets_labels_of_the_right_length(tmp_path, exported_small, sweep):
    path = write_bin(tmp_path / "in" / "n008__LIDAR_TOP__15331.pcd.bin", sweep, columns=5)
    assert path.stat().st_size % 16 == 0
    r = run(path, "-m", exported_small.onnx_path, "-o", tmp_path / "out", "-q", "--intensity-scale", 1 / 255)
    assert r.exit_code == 0, r.output
    assert [p.name for p in (tmp_path / "out").iterdir()] == ["n008__LIDAR_TOP__15331.label"]
    assert read_label(tmp_path / "out" / "n008__LIDAR_TOP__15331.label").shape == (sweep.shape[0],)


def test_five_column_file_named_bin_fails_named_and_format_override_reads_it(tmp_path, exported_small, sweep,
                                                                            tiny_scans):
    bad = write_bin(tmp_path / "in" / "000000.bin", sweep, columns=5)
    good = write_bin(tmp_path / "in" / "000001.bin", tiny_scans[1])
    r = run(bad, good, "-m", exported_small.onnx_path, "-o", tmp_path / "out", "-q")
    assert r.exit_code == 1
    assert re.search(r"error: .*000000\.bin: this looks like a float32 x 5 file", r.output)
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["000001.label"]
    r = run(bad, "-m", exported_small.onnx_path, "-o", tmp_path / "out2", "-q", "--format", "nuscenes",
            "--intensity-scale", 1 / 255)
    assert r.exit_code == 0, r.output
    assert read_label(tmp_path / "out2" / "000000.label").shape == (sweep.shape[0],)


def test_folder_of_mixed_formats(tmp_path, exported_small, tiny_scans):
    src = tmp_path / "scans"
    write_bin(src / "a.bin", tiny_scans[0])
    np.save(src / "b.npy", tiny_scans[1])
    (src / "c.pcd").write_bytes(b"VERSION 0.7\nFIELDS x y z intensity\nSIZE 4 4 4 4\nTYPE F F F F\n"
                                b"POINTS %d\nDATA binary\n" % tiny_scans[2].shape[0] + tiny_scans[2].tobytes())
    (src / "notes.txt").write_text("no scan")
    r = run(src, "-m", exported_small.onnx_path, "-o", tmp_path / "out", "-q")
    assert r.exit_code == 0, r.output
    for name, s in zip("abc", tiny_scans):
        assert read_label(tmp_path / "out" / f"{name}.label").shape == (s.shape[0],)


def ouster_like(points: np.ndarray, seed: int = 0, holes: int = 0) -> np.ndarray:
    """Ouster-style intensities (photon counts 1..5939) and ``holes`` no-return points at the origin."""
    out = points.copy()
    out[:, 3] = np.random.default_rng(seed).integers(1, 5940, points.shape[0])
    out[:holes, :3] = 0
    return out


def test_ouster_case_warns_counts_and_runs_clean_with_a_way_out(tmp_path, exported_small, tiny_scans):
    src = tmp_path / "in"
    write_bin(src / "000000.bin", ouster_like(tiny_scans[0], holes=200))
    write_bin(src / "000001.bin", tiny_scans[1])
    r = run(src, "-m", exported_small.onnx_path, "-o", tmp_path / "out", "-q")
    assert r.exit_code == 0, r.output
    assert "2 scans → " in r.stdout and "; 1 with intensities outside the model's range" in r.stdout
    assert re.search(r"warning: .*000000\.bin: intensities span 1\.\.59\d\d", r.stderr)
    labels = read_label(tmp_path / "out" / "000000.label")
    assert np.all(labels[:200] == 0), "no-return points get label 0"
    for option in (["--intensity", "none"], ["--intensity-scale", 1 / 8192]):
        r = run(src, "-m", exported_small.onnx_path, "-o", tmp_path / "o2", "-q", *option)
        assert r.exit_code == 0 and "warning" not in r.output and "outside" not in r.output, r.output
    r = run(src, "-m", exported_small.onnx_path, "-o", tmp_path / "o3", "-q", "--strict-input")
    assert r.exit_code == 1
    assert re.search(r"error: .*000000\.bin: intensities span", r.stderr) and "1 of 2 scans failed" in r.stderr
    assert (tmp_path / "o3" / "000001.label").is_file() and not (tmp_path / "o3" / "000000.label").exists()


def test_over_budget_and_graph_failures_are_that_scans_error(tmp_path, exported_small, tiny_scans, monkeypatch):
    from onnxruntime.capi.onnxruntime_pybind11_state import RuntimeException

    from scan.runtime.predictor import Predictor

    src = tmp_path / "in"
    for i, s in enumerate(tiny_scans):
        write_bin(src / f"{i:06d}.bin", s)
    r = run(src, "-m", exported_small.onnx_path, "-o", tmp_path / "out", "-q", "--max-voxels", 1000)
    assert r.exit_code == 1 and "3 of 3 scans failed" in r.stderr
    assert re.search(r"error: .*000001\.bin: [\d,]+ points in range in [\d,]+ s-voxels: "
                     r"over the budget of max_voxels=1,000", r.stderr)
    real_run = Predictor.run_graph
    calls = []

    def flaky(self, feeds):
        calls.append(1)
        if len(calls) == 2:
            raise RuntimeException("[ONNXRuntimeError] : 6 : RUNTIME_EXCEPTION : bad allocation")
        return real_run(self, feeds)

    monkeypatch.setattr(Predictor, "run_graph", flaky)
    r = run(src, "-m", exported_small.onnx_path, "-o", tmp_path / "out2", "-q")
    assert r.exit_code == 1
    assert re.search(r"error: .*000001\.bin: onnxruntime failed on this scan .*bad allocation", r.stderr)
    assert sorted(p.name for p in (tmp_path / "out2").iterdir()) == ["000000.label", "000002.label"]


def test_skip_existing_redoes_labels_of_the_wrong_size(tmp_path, exported_small, tiny_scans):
    src = tmp_path / "in"
    for i, s in enumerate(tiny_scans):
        write_bin(src / f"{i:06d}.bin", s)
    out = tmp_path / "out"
    r = run(src, "-m", exported_small.onnx_path, "-o", out, "-q")
    assert r.exit_code == 0
    good = [(out / f"{i:06d}.label").read_bytes() for i in range(3)]
    (out / "000000.label").write_bytes(b"")              # 0 bytes
    (out / "000001.label").write_bytes(good[1][:-8])     # truncated
    r = run(src, "-m", exported_small.onnx_path, "-o", out, "-q", "--skip-existing")
    assert r.exit_code == 0 and "skipping 1 scan whose" in r.stdout and "2 scans → " in r.stdout, r.output
    assert [(out / f"{i:06d}.label").read_bytes() for i in range(3)] == good


def test_leftover_temporaries_are_removed_by_the_next_run(tmp_path, exported_small, tiny_scans):
    scan = write_bin(tmp_path / "in" / "000000.bin", tiny_scans[0])
    out = tmp_path / "out"
    out.mkdir()
    orphan = out / ".000000.label.x7g2kq9a.tmp"   # what kill -9 during a write leaves
    orphan.write_bytes(b"half")
    unrelated = out / ".other.label.abcd1234.tmp"  # not this run's: left alone
    unrelated.write_bytes(b"")
    r = run(scan, "-m", exported_small.onnx_path, "-o", out, "-q")
    assert r.exit_code == 0 and "removed 1 temporary file " in r.stderr
    assert not orphan.exists() and unrelated.exists()


def test_unwritable_output_fails_before_any_scan(tmp_path, exported_small, tiny_scans, monkeypatch):
    from scan.runtime import predictor as predictor_module

    scan = write_bin(tmp_path / "in" / "000000.bin", tiny_scans[0])
    blocker = tmp_path / "file"
    blocker.write_text("a file where the output folder's parent should be")
    calls = []
    real = predictor_module.Predictor.__call__
    monkeypatch.setattr(predictor_module.Predictor, "__call__",
                        lambda self, *a, **k: calls.append(1) or real(self, *a, **k))
    r = run(scan, "-m", exported_small.onnx_path, "-o", blocker / "out", "-q")
    assert r.exit_code == 1 and "cannot write there" in r.output and "nothing was segmented" in r.output
    assert calls == [], "no scan is segmented"


def test_ctrl_c_exits_130(tmp_path, exported_small, tiny_scans, monkeypatch):
    from scan.runtime.predictor import Predictor

    src = tmp_path / "in"
    for i, s in enumerate(tiny_scans):
        write_bin(src / f"{i:06d}.bin", s)
    real_call = Predictor.__call__
    calls = []

    def interrupted(self, points, **kw):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real_call(self, points, **kw)

    monkeypatch.setattr(Predictor, "__call__", interrupted)
    r = run(src, "-m", exported_small.onnx_path, "-o", tmp_path / "out", "-q")
    assert r.exit_code == 130 and "interrupted" in r.stderr
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["000000.label"]


def test_real_sigint_exits_130(tmp_path, exported_small, tiny_scans):
    import os
    import signal
    import subprocess
    import sys
    import time

    src = tmp_path / "in"
    for i in range(40):
        write_bin(src / f"{i:06d}.bin", tiny_scans[i % 3])
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "scan.runtime.cli", str(src), "-m", str(exported_small.onnx_path),
                             "-o", str(out), "-q", "--threads", "1"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env={**os.environ, "OMP_WAIT_POLICY": "PASSIVE"},
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    deadline = time.monotonic() + 120
    while not (out.is_dir() and any(out.glob("*.label"))) and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.05)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert "interrupted" in err and "Traceback" not in err
    assert not list(out.glob(".*.tmp")), "no temporary file is left behind"


def test_leftover_temporaries_of_every_output_kind_are_removed(tmp_path, exported_small, tiny_scans):
    """--output-format npz, --objects and --render write through the same atomic writer: their
    orphans are this run's too."""
    pytest.importorskip("PIL")
    scan = write_bin(tmp_path / "in" / "000000.bin", tiny_scans[0])
    out, pictures = tmp_path / "out", tmp_path / "pictures"
    out.mkdir()
    pictures.mkdir()
    orphans = [out / ".000000.npz.a1b2c3d4.tmp", out / ".000000.json.e5f6g7h8.tmp",
               pictures / ".000000.png.i9j0k1l2.tmp"]
    for o in orphans:
        o.write_bytes(b"half")
    r = run(scan, "-m", exported_small.onnx_path, "-o", out, "-q", "--output-format", "npz", "--objects",
            "--render", pictures)
    assert r.exit_code == 0 and "removed 3 temporary files " in r.stderr, r.output
    assert not any(o.exists() for o in orphans)
    assert (out / "000000.npz").is_file() and (out / "000000.json").is_file() and (pictures / "000000.png").is_file()
