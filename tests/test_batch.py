"""One rule for a batch (runtime/parallel.py, runtime/workers.py): whatever one scan raises is its
error and the batch goes on, in one process and in workers; a worker killed by SIGKILL is its scan's
error and is replaced; workers end with their parent; only the output folder or the model ends a run."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner, Result

from scan.runtime.cli import Job, main
from scan.runtime.io import read_label, write_bin
from scan.runtime.parallel import RunAborted, RunSettings, run_scans

BARE_PROPERTY_PLY = b"ply\nformat ascii 1.0\nelement vertex 1\nproperty\nend_header\n1 2 3 4\n"


def run(*args: object) -> Result:
    return CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=False)


def scan_dir(root: Path, scans: list[np.ndarray]) -> Path:
    for i, s in enumerate(scans):
        write_bin(root / "in" / f"{i:06d}.bin", s)
    return root / "in"


@pytest.mark.parametrize("jobs", [1, 2])
def test_a_reader_bug_is_that_scans_error_and_the_batch_goes_on(tmp_path, exported_small, tiny_scans, jobs):
    src = scan_dir(tmp_path, [tiny_scans[0], tiny_scans[1]])
    (src / "000001.ply").write_bytes(BARE_PROPERTY_PLY)
    (src / "000001.bin").rename(src / "000002.bin")
    r = run(src, "-m", exported_small.onnx_path, "-o", tmp_path / "out", "-q", "--jobs", jobs)
    assert r.exit_code == 1 and "Traceback" not in r.output
    assert f"error: {src / '000001.ply'}: PLY line 'property'" in r.stderr, r.stderr
    assert "1 of 3 scans failed" in r.stderr
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["000000.label", "000002.label"]


def test_an_unexpected_exception_is_named_with_its_type(tmp_path, exported_small, tiny_scans, monkeypatch):
    from scan.runtime import parallel

    src = scan_dir(tmp_path, tiny_scans)
    real = parallel.read_scan

    def buggy(path, *a, **k):
        if path.name == "000001.bin":
            raise IndexError("list index out of range")
        return real(path, *a, **k)

    monkeypatch.setattr(parallel, "read_scan", buggy)
    r = run(src, "-m", exported_small.onnx_path, "-o", tmp_path / "out", "-q")
    assert r.exit_code == 1
    assert f"error: {src / '000001.bin'}: unexpected IndexError while reading or segmenting it" in r.stderr
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["000000.label", "000002.label"]


def test_ctrl_c_inside_compiled_code_still_stops_the_run(tmp_path, exported_small, tiny_scans, monkeypatch):
    """A KeyboardInterrupt raised inside a library's compiled code can reach Python as a
    SystemError caused by it; the batch rule must not turn that into one scan's error."""
    from scan.runtime import parallel

    src = scan_dir(tmp_path, tiny_scans)
    real = parallel.read_scan

    def interrupted(path, *a, **k):
        if path.name == "000001.bin":
            try:
                raise KeyboardInterrupt
            except KeyboardInterrupt as e:
                raise SystemError("<built-in function columns> returned a result with an exception set") from e
        return real(path, *a, **k)

    monkeypatch.setattr(parallel, "read_scan", interrupted)
    r = run(src, "-m", exported_small.onnx_path, "-o", tmp_path / "out", "-q")
    assert r.exit_code == 130, r.output
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["000000.label"]


def test_output_folder_failure_ends_the_run_with_a_summary(tmp_path, exported_small, tiny_scans, monkeypatch):
    from scan.runtime import outputs

    src = scan_dir(tmp_path, tiny_scans)
    real = outputs.write_label
    calls = []

    def disk_full(path, labels):
        calls.append(path)
        if len(calls) == 2:
            raise OSError(28, "No space left on device", str(path))
        return real(path, labels)

    monkeypatch.setattr(outputs, "write_label", disk_full)
    r = run(src, "-m", exported_small.onnx_path, "-o", tmp_path / "out", "-q")
    assert r.exit_code == 1 and "Traceback" not in r.output
    assert "cannot write the outputs of" in r.stderr and "No space left on device" in r.stderr
    assert "run ended after 2 of 3 scans: 1 written" in r.stderr, r.stderr
    assert len(calls) == 2, "the third scan is not segmented"


def test_a_worker_that_cannot_open_the_model_ends_the_run(tmp_path, exported_small, tiny_scans):
    src = scan_dir(tmp_path, tiny_scans[:2])
    jobs = [Job(p, tmp_path / "out" / (p.stem + ".label")) for p in sorted(src.glob("*.bin"))]
    with pytest.raises(RunAborted, match="a worker process cannot open the model: .*no such model file"):
        run_scans(jobs, RunSettings(model_path=tmp_path / "gone.onnx"), jobs=2)


def test_sigkilled_workers_are_their_scans_error_and_are_replaced(tmp_path, exported_small, tiny_scans):
    """SIGKILL every worker after the first outcome (one idle, one holding a scan): the scan held
    becomes that scan's error, new workers take over and every other scan is written."""
    import multiprocessing

    src = scan_dir(tmp_path, tiny_scans * 2)
    out = tmp_path / "out"
    jobs = [Job(p, out / (p.stem + ".label")) for p in sorted(src.glob("*.bin"))]
    killed = []

    def kill_workers(outcome):
        if not killed:
            for child in multiprocessing.active_children():
                if child.name == "scan-infer-worker":
                    os.kill(child.pid, signal.SIGKILL)
                    killed.append(child.pid)

    outcomes = run_scans(jobs, RunSettings(model_path=exported_small.onnx_path, threads=1), jobs=2,
                         on_done=kill_workers)
    assert len(killed) == 2
    assert len(outcomes) == len(jobs)
    errors = [o for o in outcomes if o.error is not None]
    assert len(errors) <= 1  # none when the killed busy worker had just sent its answer
    for o in errors:
        assert o.error.startswith(f"{o.task.scan}: the worker process segmenting it died (killed by SIGKILL")
    written = sorted(p.name for p in out.glob("*.label"))
    assert written == sorted(o.task.out.name for o in outcomes if o.error is None)
    assert len(written) >= len(jobs) - 1
    for o in outcomes:
        if o.error is None:
            assert read_label(o.task.out).shape == (np.fromfile(o.task.scan, np.float32).size // 4,)


def test_workers_that_keep_dying_end_the_run_with_what_was_done():
    """The parent's bookkeeping (``workers._Run``) with stand-in workers killed by SIGKILL: a death
    after a worker began its scan is that scan's error, one before is handed on, and more than
    ``MAX_DEATHS_IN_A_ROW`` deaths with no scan done in between end the run with the outcomes so far."""
    from types import SimpleNamespace

    from scan.runtime import workers

    tasks = [Job(Path(f"{i}.bin"), Path(f"{i}.label")) for i in range(6)]
    run = workers._Run(tasks, None)
    replaced = []
    pool = SimpleNamespace(replace=replaced.append)

    def dead(holds: int, started: bool):
        process = SimpleNamespace(join=lambda timeout=None: None, exitcode=-signal.SIGKILL, pid=1)
        return workers._Worker(process=process, conn=None, holds=holds, started=started)

    run.todo.clear()
    run.done[0] = workers.ScanOutcome(tasks[0])
    run.died(pool, dead(1, started=True), 1)
    assert run.done[1].error == ("1.bin: the worker process segmenting it died (killed by SIGKILL, as the kernel's "
                                 "out-of-memory killer does); a new worker took its place")
    run.died(pool, dead(2, started=False), 2)
    assert list(run.todo) == [2] and 2 not in run.done
    run.died(pool, dead(3, started=True), 3)
    assert len(replaced) == 3
    keeps_dying = r"worker processes keep dying \(4 in a row, the last killed by SIGKILL"
    with pytest.raises(RunAborted, match=keeps_dying) as e:
        run.died(pool, dead(4, started=True), 4)
    assert [o.task.scan.name for o in e.value.outcomes] == ["0.bin", "1.bin", "3.bin", "4.bin"]


def _children(pid: int) -> list[int]:
    """Pids whose parent is ``pid`` (Linux /proc)."""
    kids = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                stat = (entry / "stat").read_text()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                kids.append(int(entry.name))
    return kids


def _alive(pid: int) -> bool:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc to find the workers (Linux)")
def test_workers_end_when_the_parent_is_sigkilled(tmp_path, exported_small, tiny_scans):
    src = scan_dir(tmp_path, tiny_scans * 8)
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "scan.runtime.cli", str(src), "-m", str(exported_small.onnx_path),
                             "-o", str(out), "-q", "--jobs", "2", "--threads", "1"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, env={**os.environ, "OMP_WAIT_POLICY": "PASSIVE"})
    deadline = time.monotonic() + 180
    workers: list[int] = []
    while time.monotonic() < deadline and proc.poll() is None:
        workers = _children(proc.pid)
        if len(workers) >= 2 and out.is_dir() and any(out.glob("*.label")):
            break
        time.sleep(0.1)
    assert proc.poll() is None and len(workers) >= 2, "the run started its workers"
    proc.kill()
    proc.wait(timeout=30)
    deadline = time.monotonic() + 30
    while any(_alive(p) for p in workers) and time.monotonic() < deadline:
        time.sleep(0.1)
    left = [p for p in workers if _alive(p)]
    for p in left:
        os.kill(p, signal.SIGKILL)
    assert not left, "every worker (and the resource tracker) ended with its parent"
    proc.communicate(timeout=30)  # nobody holds the pipes open any more


def test_skip_existing_redoes_damaged_point_files_and_missing_pictures(tmp_path, exported_small, tiny_scans):
    pytest.importorskip("PIL", reason="Pillow not installed: pip install 'scan-lps[viz]'")
    src = scan_dir(tmp_path, tiny_scans[:2])
    for fmt in ("npz", "ply", "pcd"):
        out, pictures = tmp_path / f"out_{fmt}", tmp_path / f"pictures_{fmt}"
        args = [src, "-m", exported_small.onnx_path, "-o", out, "-q", "--output-format", fmt, "--render", pictures]
        assert run(*args).exit_code == 0
        files = sorted(out.iterdir()) + sorted(pictures.iterdir())
        good = {f: f.read_bytes() for f in files}
        (out / f"000000.{fmt}").write_bytes(good[out / f"000000.{fmt}"][:-7])  # truncated
        r = run(*args, "--skip-existing")
        assert r.exit_code == 0 and "skipping 1 scan whose" in r.stdout, (fmt, r.output)
        (pictures / "000001.png").unlink()                                     # a picture deleted
        r = run(*args, "--skip-existing")
        assert r.exit_code == 0 and "skipping 1 scan whose" in r.stdout, (fmt, r.output)
        assert {f: f.read_bytes() for f in files} == good
        r = run(*args, "--skip-existing")
        assert "skipping 2 scans whose" in r.stdout and "→" not in r.stdout
