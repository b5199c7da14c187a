"""The Predictor's checks on every scan and on the model file: no-return points, intensity range,
memory budget, graph failures, and metadata validation at load."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np
import onnx
import pytest

from scan.runtime.config import ScanConfig
from scan.runtime.inputs import NONE_INTENSITY, GraphRunError, InputRangeError, ScanTooLargeError
from scan.runtime.metadata import LEGACY_INPUT, METADATA_KEY, MAX_METADATA_CHARS, ModelContractError, parse_metadata
from scan.runtime.predictor import Predictor


def ouster_like(scan: np.ndarray, seed: int = 0) -> np.ndarray:
    """A scan with Ouster-style intensities (photon counts 1..5939)."""
    out = scan.copy()
    out[:, 3] = np.random.default_rng(seed).integers(1, 5940, scan.shape[0])
    return out


# ----- no-return points ---------------------------------------------------------------------------

def test_points_at_the_origin_get_label_0_and_leave_the_rest_unchanged(predictor, tiny_scans):
    scan = tiny_scans[0]
    rng = np.random.default_rng(1)
    where = np.sort(rng.choice(scan.shape[0] + 300, 300, replace=False))
    with_holes = np.zeros((scan.shape[0] + 300, 4), np.float32)
    mask = np.zeros(with_holes.shape[0], bool)
    mask[where] = True
    with_holes[~mask] = scan
    with_holes[mask, 3] = rng.uniform(0, 1, 300)  # the origin points' intensity does not matter
    got = predictor(with_holes)
    assert got.labels.shape == (with_holes.shape[0],)
    assert np.all(got.labels[mask] == 0)
    np.testing.assert_array_equal(got.labels[~mask], predictor(scan).labels)


# ----- intensity ----------------------------------------------------------------------------------

def test_exported_model_declares_its_input(predictor):
    spec = predictor.metadata.input
    assert spec.intensity == "reflectance" and spec.intensity_range == (0.0, 1.0)
    assert spec.frame["z"] == "up" and spec.frame["mounting_height_m"] == 1.73
    assert spec.point_layout == ("x", "y", "z", "intensity")


def test_old_model_without_input_section_means_semantickitti():
    meta = {"contract_version": 2, "config": ScanConfig.small().to_dict()}
    assert parse_metadata(json.dumps(meta), source="old.onnx").input == LEGACY_INPUT
    assert LEGACY_INPUT.intensity_range == (0.0, 1.0)


def test_out_of_range_intensity_warns_naming_the_scan(predictor, tiny_scans, caplog):
    scan = ouster_like(tiny_scans[0])
    with caplog.at_level(logging.WARNING, logger="scan.runtime.inputs"):
        r = predictor(scan, name="ouster_0001.bin")
    assert len(r.input_warnings) == 1
    msg = r.input_warnings[0]
    assert msg.startswith("ouster_0001.bin: intensities span 1..5939")
    assert "[0, 1]" in msg and "every point then reads the same value" in msg
    assert "--intensity-scale" in msg and "--intensity none" in msg
    assert msg in caplog.text
    assert predictor(tiny_scans[0]).input_warnings == ()


def test_strict_input_makes_it_an_error(exported_small, tiny_scans):
    strict = Predictor(exported_small.onnx_path, threads=2, strict_input=True)
    with pytest.raises(InputRangeError, match=r"s\.bin: intensities span 1\.\.5939"):
        strict(ouster_like(tiny_scans[0]), name="s.bin")
    assert strict(tiny_scans[0]).input_warnings == ()


def test_intensity_scale_is_the_way_out(exported_small, predictor, tiny_scans):
    scan = tiny_scans[1].copy()
    raw = scan.copy()
    raw[:, 3] = np.round(scan[:, 3] * 255)  # a 0..255 sensor
    scaled = Predictor(exported_small.onnx_path, threads=2, intensity_scale=1 / 255)
    r = scaled(raw)
    assert r.input_warnings == ()
    want = raw.copy()
    want[:, 3] *= np.float32(1 / 255)
    np.testing.assert_array_equal(r.labels, predictor(want).labels)


def test_intensity_none_feeds_a_constant(exported_small, predictor, tiny_scans):
    scan = ouster_like(tiny_scans[2])
    none = Predictor(exported_small.onnx_path, threads=2, intensity="none")
    r = none(scan)
    assert r.input_warnings == ()
    const = scan.copy()
    const[:, 3] = NONE_INTENSITY
    np.testing.assert_array_equal(r.labels, predictor(const).labels)
    with pytest.raises(ValueError, match="intensity must be 'as-is' or 'none'"):
        Predictor(exported_small.onnx_path, intensity="zero")


def test_real_sample_times_255_warns_and_scale_restores_it(predictor, exported_small, real_scan):
    x255 = real_scan.copy()
    x255[:, 3] *= 255
    assert predictor(real_scan).input_warnings == ()
    assert "intensities span 0..252" in predictor(x255, name="x255.bin").input_warnings[0]
    fixed = Predictor(exported_small.onnx_path, threads=2, intensity_scale=1 / 255)(x255)
    assert fixed.input_warnings == ()
    agree = float(np.mean(fixed.labels == predictor(real_scan).labels))
    assert agree > 0.999, agree  # float32 rounding of x * 255 / 255 moves a handful of points at most


# ----- memory budget and graph failures -------------------------------------------------------------

def test_scan_over_the_voxel_budget_is_refused_with_the_numbers(exported_small, tiny_scans):
    small = Predictor(exported_small.onnx_path, threads=2, max_voxels=1000)
    with pytest.raises(ScanTooLargeError, match=r"big\.bin: [\d,]+ points in range in [\d,]+ s-voxels: over the "
                                                r"budget of max_voxels=1,000"):
        small(tiny_scans[0], name="big.bin")
    few = Predictor(exported_small.onnx_path, threads=2, max_points=100)
    with pytest.raises(ScanTooLargeError, match=r"big\.bin: [\d,]+ points, over the budget of max_points=100"):
        few(tiny_scans[0], name="big.bin")


def test_voxel_count_before_preprocessing_matches_preprocessing(predictor, real_scan, tiny_scans):
    from scan.runtime.inputs import count_voxels
    from scan.runtime.preprocess import preprocess

    for scan in (real_scan, tiny_scans[0]):
        prep = preprocess(scan, predictor.config)
        assert count_voxels(scan, predictor.config) == (prep.in_range.shape[0], prep.voxel_coords[0].shape[0])
    assert count_voxels(real_scan, ScanConfig())[1] == 39_785  # the figure the budget is set against


def test_exact_budget_check_after_preprocessing(predictor, tiny_scans):
    from scan.runtime.inputs import check_budget
    from scan.runtime.preprocess import preprocess

    prep = preprocess(tiny_scans[0], predictor.config)
    m = prep.voxel_coords[0].shape[0]
    check_budget(prep, name="t.bin", max_voxels=m, max_points=10**7)
    with pytest.raises(ScanTooLargeError, match=rf"t\.bin: [\d,]+ points in range, {m:,} / [\d,]+ / [\d,]+ voxels "
                                                r"at the 3 scales and [\d,]+ neighbour pairs: over the budget"):
        check_budget(prep, name="t.bin", max_voxels=m - 1, max_points=10**7)


def test_real_sample_fits_the_default_budget(predictor, real_scan):
    assert predictor.max_voxels >= 6 * 39_785
    predictor(real_scan)


def test_onnxruntime_failure_becomes_the_scans_error(exported_small, tiny_scans, monkeypatch):
    from onnxruntime.capi.onnxruntime_pybind11_state import RuntimeException

    p = Predictor(exported_small.onnx_path, threads=2)

    class Failing:
        def __getattr__(self, name):
            return getattr(p.__dict__["_real"], name)

        def run(self, *args, **kwargs):
            raise RuntimeException("[ONNXRuntimeError] : 6 : RUNTIME_EXCEPTION : Failed to allocate memory")

    p._real = p.session
    monkeypatch.setattr(p, "session", Failing())
    with pytest.raises(GraphRunError, match=r"scan7\.bin: onnxruntime failed on this scan \(RuntimeException: .*"
                                            r"Failed to allocate memory\); it had [\d,]+ points"):
        p(tiny_scans[0], name="scan7.bin")


# ----- metadata validated at load ---------------------------------------------------------------------

def good_meta() -> dict:
    from scan.runtime.labels import class_tables

    cfg = ScanConfig.small()
    return {"contract_version": 2, "config": cfg.to_dict(), "class_tables": class_tables(19),
            "postprocess": {"top_k": cfg.top_k, "score_threshold": cfg.score_threshold, "nms_kernel": cfg.nms_kernel}}


def edited(path: str, value) -> dict:
    meta = good_meta()
    *parents, last = path.split(".")
    d = meta
    for k in parents:
        d = d[k]
    d[last] = value
    return meta


@pytest.mark.parametrize("field, value, match", [
    ("config.voxel_size", [0, 0.2, 0.1], "config.*voxel_size must be positive"),
    ("config.voxel_size", [-0.2, 0.2, 0.1], "voxel_size must be positive"),
    ("config.voxel_size", [float("nan"), 0.2, 0.1], "voxel_size must be three finite numbers"),
    ("config.voxel_size", [1e-7, 1e-7, 1e-7], "voxel_size .* makes a grid of"),
    ("config.range_max", [48, 48, -3.0], "range_max must exceed range_min"),
    ("config.top_k", -1, "top_k must be an integer >= 1"),
    ("config.top_k", 10**6, "top_k must be at most 32767"),
    ("config.score_threshold", float("nan"), "score_threshold must be a number in"),
    ("config.nms_kernel", 4, "nms_kernel must be an odd number"),
    ("config.thing_classes", [1, 2, 25], "thing_classes must be distinct learning ids in 1..num_classes=19"),
    ("config.channels", "32", "channels must be an integer"),
    ("config.num_classes", 7, "thing_classes|num_classes"),
    ("config", [1, 2], "'config': expected an object"),
    ("postprocess.top_k", 5, "'postprocess.top_k': 5 differs from config.top_k 100"),
    ("class_tables.names", ["a"], "'class_tables.names': expected 20 names"),
    ("class_tables.things", [1, 2], r"'class_tables.things': \[1, 2\] differs from config.thing_classes"),
    ("class_tables.dataset", "nuscenes", r"'class_tables.dataset': 'nuscenes' with config.num_classes=19"),
    ("class_tables.dataset", 7, r"'class_tables.dataset': 7 with config.num_classes=19"),
    ("input", {"intensity": "lumens"}, "'input.intensity'"),
    ("input", {"intensity": "reflectance", "intensity_range": [1, 0]}, "'input.intensity_range'"),
])
def test_bad_metadata_fields_are_named(field, value, match):
    text = json.dumps(edited(field, value))
    with pytest.raises(ModelContractError, match=match) as e:
        parse_metadata(text, source="m.onnx")
    assert str(e.value).startswith("m.onnx: ")


def test_good_metadata_parses():
    assert parse_metadata(json.dumps(good_meta()), source="m.onnx").config == ScanConfig.small()


def test_the_dataset_is_read_from_the_class_tables():
    """The model's class tables name its dataset; a file without them has only its class count."""
    from scan.runtime.labels import class_tables

    assert parse_metadata(json.dumps(good_meta()), source="m.onnx").dataset == "semantickitti"
    nus = good_meta()
    nus["config"].update(num_classes=16, thing_classes=list(range(1, 11)))
    nus["class_tables"] = class_tables(16)
    assert parse_metadata(json.dumps(nus), source="m.onnx").dataset == "nuscenes"
    del nus["class_tables"]
    assert parse_metadata(json.dumps(nus), source="m.onnx").dataset == "nuscenes"


def test_config_class_fields_agree_with_the_class_tables():
    from scan.runtime.labels import class_fields, class_tables

    for dataset, n in (("semantickitti", 19), ("nuscenes", 16)):
        cfg = ScanConfig().replace(**class_fields(dataset))
        tables = class_tables(cfg.num_classes)
        assert cfg.num_classes == n and tables["dataset"] == dataset
        assert list(cfg.thing_classes) == tables["things"] and len(tables["names"]) == n + 1
    assert ScanConfig().replace(**class_fields("semantickitti")) == ScanConfig()
    with pytest.raises(ValueError, match="no class tables for dataset 'waymo'"):
        class_fields("waymo")


@pytest.mark.parametrize("text, match", [
    ("[" * 100_000 + "]" * 100_000, "nested too deeply"),
    ('{"a": ' * 100_000 + "1" + "}" * 100_000, "nested too deeply"),
    ("[1, 2]", "not a JSON object"),
    ('{"contract_version": 2, "config": {}} trailing', "not valid JSON"),
    ("1" * 5000, "not valid JSON"),  # an integer too long to convert (ValueError)
    ("", "not valid JSON"),
])
def test_malformed_json_of_any_shape_is_a_contract_error(text, match):
    with pytest.raises(ModelContractError, match=match):
        parse_metadata(text, source="m.onnx")


def test_oversized_metadata_is_refused_before_parsing():
    meta = good_meta()
    meta["extra"] = "x" * (MAX_METADATA_CHARS + 1)
    with pytest.raises(ModelContractError, match=r"m\.onnx: metadata 'scan_lps' is [\d,]+ characters"):
        parse_metadata(json.dumps(meta), source="m.onnx")


def onnx_with_metadata(src: Path, dst: Path, text: str) -> Path:
    proto = onnx.load(str(src))
    for m in proto.metadata_props:
        if m.key == METADATA_KEY:
            m.value = text
    onnx.save_model(proto, str(dst))
    return dst


def test_model_files_with_bad_metadata_fail_at_open(exported_small, tmp_path):
    proto = onnx.load(str(exported_small.onnx_path))
    (entry,) = [m for m in proto.metadata_props if m.key == METADATA_KEY]
    meta = json.loads(entry.value)
    meta["config"]["voxel_size"] = [0.0, 0.2, 0.1]
    path = onnx_with_metadata(exported_small.onnx_path, tmp_path / "zero.onnx", json.dumps(meta))
    with pytest.raises(ModelContractError, match=r"zero\.onnx: metadata field 'config': voxel_size must be positive"):
        Predictor(path)
    path = onnx_with_metadata(exported_small.onnx_path, tmp_path / "deep.onnx", "[" * 100_000 + "]" * 100_000)
    with pytest.raises(ModelContractError, match=r"deep\.onnx: .*nested too deeply"):
        Predictor(path)


def test_class_count_must_match_the_graph_output(exported_small, tmp_path):
    from scan.runtime.labels import class_tables

    proto = onnx.load(str(exported_small.onnx_path))
    (entry,) = [m for m in proto.metadata_props if m.key == METADATA_KEY]
    meta = json.loads(entry.value)
    meta["config"].update(num_classes=16, thing_classes=list(range(1, 11)))
    meta["class_tables"] = class_tables(16)
    path = onnx_with_metadata(exported_small.onnx_path, tmp_path / "nc.onnx", json.dumps(meta))
    with pytest.raises(ModelContractError, match=r"nc\.onnx: graph output semantic_logits has shape .*19\].*"
                                                 r"num_classes=16"):
        Predictor(path)


def test_structured_array_is_refused_with_a_pointer_to_the_adapter(predictor):
    rec = np.zeros(4, [("x", "f4"), ("y", "f4"), ("z", "f4"), ("intensity", "f4")])
    with pytest.raises(ValueError, match=r"cloud: a structured array .*pointcloud2\.from_structured"):
        predictor(rec, name="cloud")


def test_input_section_by_intensity_convention():
    from scan.runtime.metadata import input_section

    nus = ScanConfig(num_classes=16, thing_classes=tuple(range(1, 11)), intensity_unit=1 / 255)
    sec = input_section(nus)
    assert sec["intensity"] == "nuscenes" and sec["intensity_range"] == [0.0, 255.0]
    assert sec["frame"]["mounting_height_m"] == 1.84
    assert input_section(ScanConfig(use_intensity=False))["intensity"] == "none"
    assert input_section(ScanConfig(intensity_unit=0.5))["intensity_range"] == [0.0, 2.0]
    for cfg in (nus, ScanConfig(use_intensity=False), ScanConfig()):
        meta = {"contract_version": 2, "config": cfg.to_dict(), "input": input_section(cfg)}
        spec = parse_metadata(json.dumps(meta), source="m.onnx").input
        assert spec.intensity == input_section(cfg)["intensity"]
    meta = {"contract_version": 2, "config": ScanConfig().to_dict(),
            "input": input_section(ScanConfig(use_intensity=False))}
    with pytest.raises(ModelContractError, match="'input.intensity': 'none' but config.use_intensity is true"):
        parse_metadata(json.dumps(meta), source="m.onnx")


def test_initializer_shapes_match_the_onnx_package(exported_small):
    from scan.runtime.onnx_weights import initializer_shapes

    proto = onnx.load(str(exported_small.onnx_path))
    assert initializer_shapes(exported_small.onnx_path) == {t.name: tuple(t.dims) for t in proto.graph.initializer}


def test_channels_must_match_the_graph_weights(exported_small, tmp_path):
    proto = onnx.load(str(exported_small.onnx_path))
    (entry,) = [m for m in proto.metadata_props if m.key == METADATA_KEY]
    meta = json.loads(entry.value)
    assert meta["config"]["channels"] == 32
    meta["config"]["channels"] = 64
    path = onnx_with_metadata(exported_small.onnx_path, tmp_path / "ch.onnx", json.dumps(meta))
    with pytest.raises(ModelContractError, match=r"ch\.onnx: metadata field 'config.channels': 64, but the graph's "
                                                 r"input layer .* has shape \[32, 7\]"):
        Predictor(path)
