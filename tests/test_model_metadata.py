"""The model file's training, parity and evaluation sections: embedded by scan-export without
touching the graph, read back by scan-infer --info; a saved config's old key name still loads."""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import numpy as np
import onnx
import pytest
from click.testing import CliRunner

from scan.export.cli import main as export_main
from scan.export.model_metadata import embed_metadata, evaluation_section, training_section
from scan.export.onnx_export import ParityReport
from scan.runtime.metadata import METADATA_KEY
from scan.runtime.modelinfo import describe_model
from scan.runtime.predictor import Predictor

MODELS = Path(__file__).resolve().parents[1] / "models"


def _meta(path: Path) -> dict:
    (entry,) = [e for e in onnx.load(str(path)).metadata_props if e.key == METADATA_KEY]
    return json.loads(entry.value)


def _graph(path: Path) -> bytes:
    return onnx.load(str(path)).graph.SerializeToString()


def _with_old_config_key(src: Path, dst: Path) -> Path:
    """A copy of ``src`` whose metadata spells config.intensity_unit by its old name, written with
    onnx directly (not with the code under test)."""
    proto = onnx.load(str(src))
    (entry,) = [e for e in proto.metadata_props if e.key == METADATA_KEY]
    meta = json.loads(entry.value)
    meta["config"]["intensity_scale"] = meta["config"].pop("intensity_unit")
    entry.value = json.dumps(meta)
    onnx.save_model(proto, str(dst))
    return dst


def _eval_doc(sha: str | None) -> dict:
    result = {"num_scans": 2, "min_points": 50, "pq": 0.5, "pq_dagger": 0.55, "sq": 0.8, "rq": 0.625, "miou": 0.6,
              "pq_present": 0.52, "miou_present": 0.61, "per_class": {"car": {}}, "pq_things": 0.4}
    return {"weights_sha256": sha, "synthetic": result, "other": dict(result), "machine": "test",
            "figures": {"other": ["num_scans", "miou"]}, "notes": {"other": "mIoU only"}}


def test_grouped_results_become_one_set_each():
    """A group of scan-eval results (one per sensor) gives a set per result, named group/name;
    a group holding anything but results is not a set."""
    doc = _eval_doc(None)
    result = doc.pop("synthetic")
    doc.pop("other")
    doc["per_sensor"] = {"VLP-16": result, "OS1-64": dict(result, pq=0.25)}
    doc["not_a_group"] = {"VLP-16": result, "label": "x"}
    ev = evaluation_section(doc, "e.json", None)
    assert sorted(ev["sets"]) == ["per_sensor/OS1-64", "per_sensor/VLP-16"]
    assert ev["sets"]["per_sensor/OS1-64"]["pq"] == 0.25 and ev["sets"]["per_sensor/VLP-16"]["pq"] == 0.5
    assert "per_class" not in ev["sets"]["per_sensor/VLP-16"]


def test_a_model_file_with_the_old_config_key_loads_the_same(tmp_path, exported_small, tiny_scans):
    old = _with_old_config_key(exported_small.onnx_path, tmp_path / "old.onnx")
    assert "intensity_scale" in _meta(old)["config"]
    a, b = Predictor(exported_small.onnx_path, threads=1), Predictor(old, threads=1)
    assert a.config == b.config
    np.testing.assert_array_equal(a(tiny_scans[0]).labels, b(tiny_scans[0]).labels)


def test_embed_metadata_rewrites_only_the_metadata(tmp_path, exported_small, tiny_scans):
    path = _with_old_config_key(exported_small.onnx_path, tmp_path / "m.onnx")
    before = _graph(path)
    meta = embed_metadata(path, {"training": training_section({"data": "three synthetic scans"}, "t.json")})
    assert _graph(path) == before == _graph(exported_small.onnx_path)
    assert meta == _meta(path)
    assert meta["training"] == {"data": "three synthetic scans"}
    assert "intensity_unit" in meta["config"] and "intensity_scale" not in meta["config"]  # today's names
    np.testing.assert_array_equal(Predictor(path, threads=1)(tiny_scans[0]).labels,
                                  Predictor(exported_small.onnx_path, threads=1)(tiny_scans[0]).labels)
    info = describe_model(path)
    assert 'training:\n  data: "three synthetic scans"' in info
    assert "not in this file: parity, evaluation" in info
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.onnx"]  # written atomically


def test_evaluation_and_parity_sections_read_back_by_info(tmp_path, exported_small):
    ev = evaluation_section(_eval_doc("abc"), "e.json", "abc")
    assert ev["sets"]["synthetic"] == {k: v for k, v in _eval_doc("abc")["synthetic"].items()
                                       if k not in ("per_class", "pq_things")}
    assert ev["sets"]["other"] == {"num_scans": 2, "miou": 0.6} and ev["machine"] == "test"
    with pytest.raises(ValueError, match="e.json: its figures are of the weights with SHA-256 abc"):
        evaluation_section(_eval_doc("abc"), "e.json", "def")
    with pytest.raises(ValueError, match="holds no scan-eval result"):
        evaluation_section({"x": 1}, "e.json", None)
    with pytest.raises(ValueError, match="needs a 'data' entry"):
        training_section({"steps": 3}, "t.json")
    path = shutil.copy(exported_small.onnx_path, tmp_path / "m.onnx")
    from scan.export.model_metadata import parity_section

    report = ParityReport(scans=4, max_abs_logits=1.5e-5, max_abs_offsets=1e-6, max_abs_heatmap=3e-7,
                          argmax_agreement=1.0, panoptic_agreement=0.9995, max_abs_probability=2e-6)
    embed_metadata(path, {"evaluation": ev, "parity": parity_section(report)})
    info = describe_model(Path(path))
    assert ("parity (torch vs onnxruntime, 4 scans): max |Δ| logits 1.50e-05, offsets 1.00e-06, heatmap 3.00e-07, "
            "class probability 2.00e-06; argmax agreement 1.000000, panoptic agreement 0.999500") in info
    assert ("  synthetic: 2 scans, min points 50: PQ 50.0, PQ† 55.0, SQ 80.0, RQ 62.5, mIoU 60.0, PQ present 52.0, "
            "mIoU present 61.0") in info
    assert "  other: 2 scans, min points ?: mIoU 60.0  (mIoU only)" in info
    assert 'data: "none: random initialisation"' in info and "not in this file" not in info


def test_export_metadata_only_keeps_the_graph(tmp_path, exported_small):
    """scan-export --metadata-only: the file must come from the checkpoint; only metadata changes."""
    from scan.checkpoint import save_checkpoint

    model = exported_small.model
    ckpt = save_checkpoint(tmp_path / "c.pt", {"model": model.state_dict(), "config": model.config.to_dict()})
    sha = hashlib.sha256(ckpt.read_bytes()).hexdigest()
    path = shutil.copy(exported_small.onnx_path, tmp_path / "m.onnx")
    ev = tmp_path / "e.json"
    ev.write_text(json.dumps(_eval_doc(sha)))
    args = ["--checkpoint", str(ckpt), "--metadata-only", "-o", str(path), "--evaluation", str(ev)]
    r = CliRunner().invoke(export_main, args)
    assert r.exit_code == 1 and "was exported from the checkpoint with SHA-256 None" in r.output
    embed_metadata(path, {"checkpoint_sha256": sha})
    graph = _graph(Path(path))
    r = CliRunner().invoke(export_main, args)
    assert r.exit_code == 0, r.output
    assert f"wrote the metadata of {path}: evaluation" in r.output and "exporting" not in r.output
    assert _graph(Path(path)) == graph and _meta(Path(path))["evaluation"]["sets"]["other"]["miou"] == 0.6
    ev.write_text(json.dumps(_eval_doc("other weights")))
    r = CliRunner().invoke(export_main, args)
    assert r.exit_code == 1 and "its figures are of the weights with SHA-256 other weights" in r.output
    r = CliRunner().invoke(export_main, ["--random-init", "--metadata-only", "-o", str(path)])
    assert r.exit_code == 2 and "--metadata-only needs --checkpoint" in r.output


@pytest.mark.slow
def test_export_metadata_only_verify_embeds_parity_and_reads_any_scan_format(tmp_path, exported_small, tiny_scans):
    from scan.checkpoint import save_checkpoint

    model = exported_small.model
    ckpt = save_checkpoint(tmp_path / "c.pt", {"model": model.state_dict(), "config": model.config.to_dict()})
    path = shutil.copy(exported_small.onnx_path, tmp_path / "m.onnx")
    embed_metadata(path, {"checkpoint_sha256": hashlib.sha256(ckpt.read_bytes()).hexdigest()})
    scan = tmp_path / "scan.pcd"
    pts = tiny_scans[0]
    n = pts.shape[0]
    header = ("# .PCD v0.7\nVERSION 0.7\nFIELDS x y z intensity\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\n"
              f"WIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA binary\n")
    scan.write_bytes(header.encode() + np.ascontiguousarray(pts[:, :4], "<f4").tobytes())
    r = CliRunner().invoke(export_main, ["--checkpoint", str(ckpt), "--metadata-only", "-o", str(path), "--verify",
                                         "--verify-scan", str(scan)])
    assert r.exit_code == 0, r.output
    assert "parity: 4 scans" in r.output
    parity = _meta(Path(path))["parity"]
    assert parity["scans"] == 4 and parity["tolerances"]["max_abs_logits"] == 1e-4
    assert parity["max_abs_logits"] <= 1e-4 and parity["panoptic_agreement"] >= 0.999


def test_bundled_model_info_shows_the_card_figures():
    """The bundled model carries its training data, parity and evaluation: --info prints the
    figures of models/scan_default_eval.json (the card's), from the weights it ships."""
    ev = json.loads((MODELS / "scan_default_eval.json").read_text())
    meta = Predictor().metadata.raw
    assert ev["weights_sha256"] == meta["checkpoint_sha256"]
    for name, figures in meta["evaluation"]["sets"].items():
        assert figures and all(ev[name][k] == v for k, v in figures.items()), name
    assert set(meta["evaluation"]["sets"]) == {"synthetic_heldout", "real_sample", "kitti360_sample"}
    assert "pq" not in meta["evaluation"]["sets"]["kitti360_sample"]  # its cars share one instance id
    assert meta["training"]["data"] == json.loads((MODELS / "scan_default_training.json").read_text())["data"]
    assert meta["parity"]["scans"] == 4 and meta["parity"]["max_abs_logits"] <= meta["parity"]["tolerances"][
        "max_abs_logits"]
    info = describe_model(None)
    synth = ev["synthetic_heldout"]
    assert (f"  synthetic_heldout: 40 scans, min points 50: PQ {100 * synth['pq']:.1f}, PQ† "
            f"{100 * synth['pq_dagger']:.1f}") in info
    assert "  kitti360_sample: 10 scans, min points 50: mIoU 18.1, mIoU present 20.2" in info
    assert "parity (torch vs onnxruntime, 4 scans)" in info and "training:" in info
    assert "not in this file" not in info
