"""No code runs from a checkpoint: one loader (``scan.checkpoint``, weights_only) for training, export and
fine-tuning; run-folder config errors on ``--resume``; TrainSettings refuses unknown keys."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest
import torch
from click.testing import CliRunner

from scan.checkpoint import (
    CheckpointError,
    checkpoint_config,
    load_model_weights,
    numpy_rng_state,
    read_checkpoint,
    save_checkpoint,
    set_numpy_rng_state,
)
from scan.runtime.config import ScanConfig
from scan.train import TrainSettings, read_run_config

DEFAULT_WEIGHTS = Path(__file__).resolve().parents[1] / "models" / "scan_default.pt"


class Payload:
    """Unpickling this calls ``os.system`` to create a marker file: what a malicious checkpoint does."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def evil_checkpoint(path: Path, marker: Path, *, kind: str = "training") -> Path:
    """A checkpoint whose pickle would run ``touch MARKER``, shaped like ours so that only the payload differs."""
    base = {"model": {"w": torch.zeros(2)}, "config": ScanConfig.small().to_dict(), "hook": Payload(marker)}
    if kind == "training":
        base.update(format="scan-train-checkpoint", version=1)
    torch.save(base, path)
    return path


def test_the_payload_really_runs_code_when_loaded_unsafely(tmp_path):
    # The control: without weights_only the marker appears, so the refusals below mean something.
    marker = tmp_path / "pwned"
    path = evil_checkpoint(tmp_path / "evil.pt", marker)
    torch.load(path, weights_only=False)
    assert marker.exists()


@pytest.mark.parametrize("loader", [read_checkpoint, load_model_weights, checkpoint_config])
def test_malicious_checkpoint_is_refused_without_running(tmp_path, loader):
    marker = tmp_path / "pwned"
    path = evil_checkpoint(tmp_path / "evil.pt", marker)
    with pytest.raises(CheckpointError, match=r"evil\.pt: refused: the file holds objects other than tensors"):
        loader(path)
    assert not marker.exists()


def test_scan_export_refuses_a_malicious_checkpoint(tmp_path):
    from scan.export.cli import main as export_main

    marker = tmp_path / "pwned"
    path = evil_checkpoint(tmp_path / "evil.pt", marker, kind="weights")
    r = CliRunner().invoke(export_main, ["--checkpoint", str(path), "-o", str(tmp_path / "m.onnx")])
    assert r.exit_code != 0 and "refused" in r.output, r.output
    assert not marker.exists() and not (tmp_path / "m.onnx").exists()


def test_scan_train_resume_refuses_a_malicious_checkpoint(tmp_path):
    from scan.train import CHECKPOINT_NAME, CONFIG_NAME
    from scan.train_cli import main as train_main

    from helpers import write_tiny_tree  # the tiny SemanticKITTI tree of the training tests

    root = write_tiny_tree(tmp_path / "data", {"00": [1, 2]})
    run = tmp_path / "run"
    r = CliRunner().invoke(train_main, ["--data", str(root), "--split", "train", "--config", "small", "--epochs", "1",
                                        "--batch-size", "1", "--max-steps", "1", "--out", str(run), "--threads", "1"])
    assert r.exit_code == 0, r.output
    marker = tmp_path / "pwned"
    evil_checkpoint(run / CHECKPOINT_NAME, marker)
    r = CliRunner().invoke(train_main, ["--out", str(run), "--resume", "--max-steps", "2"])
    assert r.exit_code != 0 and "refused" in r.output, r.output
    assert not marker.exists()
    assert (run / CONFIG_NAME).is_file()


def test_what_training_saves_loads_with_weights_only(tmp_path):
    import numpy as np

    np.random.seed(7)
    state = numpy_rng_state()
    a = np.random.random(5)
    set_numpy_rng_state(state)
    np.testing.assert_array_equal(np.random.random(5), a)
    model = torch.nn.Linear(3, 2)
    opt = torch.optim.Adam(model.parameters())
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=0.1, total_steps=5)
    model(torch.ones(1, 3)).sum().backward()
    opt.step()
    sched.step()
    path = save_checkpoint(tmp_path / "c.pt", {"model": model.state_dict(), "optimizer": opt.state_dict(),
                                               "scheduler": sched.state_dict(), "rng": {"numpy": state}})
    back = read_checkpoint(path)
    assert back["rng"]["numpy"] == state
    with pytest.raises(TypeError, match="weights_only loading refuses"):
        save_checkpoint(tmp_path / "bad.pt", {"hook": Payload(tmp_path / "never")})
    assert not (tmp_path / "bad.pt").exists() and not (tmp_path / "never").exists()


def test_older_checkpoints_with_numpy_rng_arrays_still_load(tmp_path):
    import numpy as np

    np.random.seed(3)
    legacy = np.random.get_state()  # a tuple holding a uint32 array, as scan-train saved it before
    a = np.random.random(4)
    torch.save({"rng": {"numpy": legacy}}, tmp_path / "old.pt")
    back = read_checkpoint(tmp_path / "old.pt")["rng"]["numpy"]
    set_numpy_rng_state(back)
    np.testing.assert_array_equal(np.random.random(4), a)


def test_load_model_weights_reads_every_checkpoint_kind(tmp_path):
    if not DEFAULT_WEIGHTS.is_file():
        pytest.skip(f"{DEFAULT_WEIGHTS} is not in this checkout")
    weights = load_model_weights(DEFAULT_WEIGHTS)
    from scan.model import ScanModel

    config, _ = checkpoint_config(DEFAULT_WEIGHTS)
    ScanModel(ScanConfig.from_dict(config)).load_state_dict(weights)  # strict: every name matches
    torch.save({f"module.{k}": v for k, v in weights.items()}, tmp_path / "bare.pt")
    assert load_model_weights(tmp_path / "bare.pt").keys() == weights.keys()
    torch.save([1, 2], tmp_path / "list.pt")
    with pytest.raises(CheckpointError, match=r"list\.pt: not a SCAN checkpoint"):
        load_model_weights(tmp_path / "list.pt")


# ----- run-folder config.json and TrainSettings --------------------------------------------------

def good_run_config() -> dict:
    return {"model": ScanConfig.small().to_dict(), "train": TrainSettings().to_dict(),
            "data": {"dataset": "semantickitti", "root": "/data", "split": "train"}}


@pytest.mark.parametrize("text, match", [
    ("", "not valid JSON"),
    ('{"model": {"channels": 32', "not valid JSON"),            # truncated
    ("{}", r"no \['model', 'train', 'data'\] section"),
    ("[]", "expected a JSON object, got list"),
    ("[" * 100_000, "not valid JSON"),
])
def test_damaged_run_config_is_a_clear_error(tmp_path, text, match):
    path = tmp_path / "config.json"
    path.write_text(text)
    with pytest.raises(ValueError, match=match) as e:
        read_run_config(path)
    assert str(path) in str(e.value)


def test_run_config_fields_are_checked(tmp_path):
    path = tmp_path / "config.json"
    doc = good_run_config()
    path.write_text(json.dumps(doc))
    assert read_run_config(path)["model"] == doc["model"]
    doc["train"]["learning_rate"] = 1
    path.write_text(json.dumps(doc))
    with pytest.raises(ValueError, match=r"unknown TrainSettings fields: \['learning_rate'\]"):
        read_run_config(path)
    doc = good_run_config()
    doc["model"]["voxel_size"] = [0, 0, 0]
    path.write_text(json.dumps(doc))
    with pytest.raises(ValueError, match="voxel_size must be positive"):
        read_run_config(path)


def test_config_reads_the_old_name_of_intensity_unit(tmp_path):
    """intensity_unit was saved as intensity_scale: a checkpoint (and a run's config.json) with the
    old key loads with the same value; a config gives one or the other, and only the new one is written."""
    old = {k: v for k, v in ScanConfig.small().to_dict().items() if k != "intensity_unit"}
    old["intensity_scale"] = 0.5
    assert ScanConfig.from_dict(old) == ScanConfig.small().replace(intensity_unit=0.5)
    assert "intensity_scale" not in ScanConfig.small().to_dict() and "intensity_unit" in ScanConfig.small().to_dict()
    with pytest.raises(ValueError, match="both intensity_unit and its other spelling intensity_scale"):
        ScanConfig.from_dict({**old, "intensity_unit": 0.5})
    from scan.export.onnx_export import load_checkpoint
    from scan.model import ScanModel

    weights = ScanModel(ScanConfig.small()).state_dict()
    torch.save({"model": weights, "config": old, "step": 1}, tmp_path / "old.pt")
    model, _ = load_checkpoint(tmp_path / "old.pt")
    assert model.config.intensity_unit == 0.5


def test_train_settings_from_dict_rejects_unknown_keys():
    assert TrainSettings.from_dict(TrainSettings(epochs=3).to_dict()) == TrainSettings(epochs=3)
    with pytest.raises(ValueError, match=r"unknown TrainSettings fields: \['epoch'\]"):
        TrainSettings.from_dict({"epoch": 3})


@pytest.mark.parametrize("content", ["", '{"model": {', "{}"])
def test_scan_train_resume_with_damaged_config_json(tmp_path, content):
    from scan.train_cli import main as train_main

    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text(content)
    r = CliRunner().invoke(train_main, ["--out", str(run), "--resume"])
    assert r.exit_code == 1, r.output
    assert r.output.startswith("Error: ") and "config.json" in r.output and "Traceback" not in r.output


@pytest.mark.parametrize("field, value, match", [
    ("lr", "fast", "lr must be a number, got 'fast'"),
    ("epochs", 2.5, "epochs must be an integer"),
    ("augment", "yes", "augment must be true or false"),
    ("lr", -1.0, "lr and lr_factor must be positive finite numbers"),
])
def test_scan_train_resume_with_a_bad_setting_names_it(tmp_path, field, value, match):
    from scan.train_cli import main as train_main

    run = tmp_path / "run"
    run.mkdir()
    doc = good_run_config()
    doc["train"][field] = value
    (run / "config.json").write_text(json.dumps(doc))
    r = CliRunner().invoke(train_main, ["--out", str(run), "--resume"])
    assert r.exit_code == 1 and "Traceback" not in r.output, r.output
    assert r.output.startswith(f"Error: {run / 'config.json'}: ") and match in r.output, r.output


@pytest.mark.filterwarnings("ignore:Detected pickle protocol")
def test_plain_pickle_checkpoint_is_refused_without_torchs_unsafe_advice(tmp_path):
    import pickle

    marker = tmp_path / "pwned"
    path = tmp_path / "legacy.pt"
    with open(path, "wb") as f:
        pickle.dump({"model": Payload(marker)}, f)  # a plain pickle, as torch.save before zip files
    for loader in (read_checkpoint, load_model_weights):
        with pytest.raises(CheckpointError, match=r"legacy\.pt: refused") as e:
            loader(path)
        assert "weights_only" not in str(e.value) and "will likely succeed" not in str(e.value)
    assert not marker.exists()
