"""Choosing the pre-processing path: ``Predictor(pre_processing=...)``, ``scan-infer --pre-processing``,
``--info`` and the fallback to numpy where the C extension was not built (simulated where it was)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
from click.testing import CliRunner
from compiled_path import require_compiled

from scan.runtime import preprocess as pre
from scan.runtime.cli import main
from scan.runtime.io import read_label, write_bin
from scan.runtime.predictor import Predictor


@pytest.fixture
def no_extension(monkeypatch: pytest.MonkeyPatch) -> None:
    """As if the C extension had not been built (an install without a compiler)."""
    monkeypatch.setattr(pre, "compiled_available", lambda: False)


def test_without_the_extension_auto_is_numpy_and_compiled_is_refused(no_extension: None, exported_small: Any,
                                                                    tiny_scans: list[np.ndarray],
                                                                    tmp_path: Path) -> None:
    assert pre.resolve_backend("auto") == "numpy"
    with pytest.raises(ImportError, match="C compiler at hand"):
        pre.resolve_backend("compiled")
    assert Predictor(exported_small.onnx_path, threads=1).pre_processing == "numpy"
    assert "pre-processing: numpy (the compiled path's C extension was not built" in pre.describe_backend()
    scan = write_bin(tmp_path / "a.bin", tiny_scans[0])
    res = CliRunner().invoke(main, [str(scan), "-m", str(exported_small.onnx_path), "-o", str(tmp_path / "out"),
                                    "--pre-processing", "compiled"])
    assert res.exit_code == 2 and "C compiler at hand" in res.output


def test_predictor_rejects_an_unknown_path(exported_small: Any) -> None:
    with pytest.raises(ValueError, match="pre-processing must be one of auto, numpy, compiled"):
        Predictor(exported_small.onnx_path, pre_processing="gpu")


def test_both_paths_give_the_same_labels(exported_small: Any, tiny_scans: list[np.ndarray], tmp_path: Path) -> None:
    """The Predictor and scan-infer on each path: the same labels, and --info names the default."""
    require_compiled()
    by_path = {p: Predictor(exported_small.onnx_path, threads=1, pre_processing=p) for p in ("numpy", "compiled")}
    assert {p: q.pre_processing for p, q in by_path.items()} == {"numpy": "numpy", "compiled": "compiled"}
    assert Predictor(exported_small.onnx_path, threads=1).pre_processing == "compiled"
    for scan in tiny_scans[:2]:
        a, b = (by_path[p](scan) for p in ("numpy", "compiled"))
        assert np.array_equal(a.labels, b.labels) and np.array_equal(a.confidence, b.confidence)
    scan = write_bin(tmp_path / "a.bin", tiny_scans[0])
    for path in ("numpy", "compiled"):
        res = CliRunner().invoke(main, [str(scan), "-m", str(exported_small.onnx_path), "-o", str(tmp_path / path),
                                        "--pre-processing", path, "--threads", "1", "-q"])
        assert res.exit_code == 0, res.output
    assert np.array_equal(read_label(tmp_path / "numpy" / "a.label"), read_label(tmp_path / "compiled" / "a.label"))
    info = CliRunner().invoke(main, ["--info", str(exported_small.onnx_path)])
    assert info.exit_code == 0 and "pre-processing: compiled (C extension)" in info.output
