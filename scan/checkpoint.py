"""The one checkpoint module: reading and writing torch checkpoints without running code from them.

Every checkpoint is loaded with ``torch.load(..., weights_only=True)``: torch's restricted
unpickler, which rebuilds tensors, numbers, strings, lists, tuples and dicts and refuses any other
object (so a file whose pickle would call ``os.system`` is refused before anything runs). What we
save holds only those types: the model's and optimiser's state dicts, the scheduler's state,
the RNG states (numpy's as plain numbers, see ``numpy_rng_state``), settings and the config.
Plain numpy arrays are also let through (their unpickling builds arrays and calls nothing else), so
checkpoints written before that still load.

Used by training (``scan/train.py``: save, resume), export and evaluation (``load_model``: the
model a checkpoint describes) and fine-tuning (``load_model_weights`` + ``load_weights_into``: the
weights of any of our checkpoint kinds into a model of today's config).

Checkpoint kinds read here:

* a training checkpoint (``format`` = ``CHECKPOINT_FORMAT``): model, optimizer, scheduler, rng, ...;
* a weights file such as ``models/scan_default.pt``: ``{"model": state_dict, "config": {...}}``
  (``state_dict`` is accepted for ``model``);
* for ``load_model_weights`` only, also a bare state dict (name → tensor).
"""

from __future__ import annotations

import io
import os
import pickle
import pickletools
import re
from pathlib import Path
from typing import Any

import numpy as np
import torch

from scan.model import ScanModel
from scan.runtime.config import ScanConfig
from scan.runtime.io import atomic_write_bytes

__all__ = ["CHECKPOINT_FORMAT", "CHECKPOINT_VERSION", "CheckpointError", "save_checkpoint", "read_checkpoint",
           "load_training_checkpoint", "load_model_weights", "checkpoint_config", "numpy_rng_state",
           "set_numpy_rng_state"]

CHECKPOINT_FORMAT = "scan-train-checkpoint"
CHECKPOINT_VERSION = 1


def _numpy_array_globals() -> list[Any]:
    """What unpickling a plain numpy array needs: it builds arrays and dtypes, and calls nothing else.

    Checkpoints written before ``numpy_rng_state`` existed hold numpy's RNG state as an array.
    """
    try:
        from numpy._core.multiarray import _reconstruct  # numpy >= 2
    except ImportError:  # pragma: no cover - numpy 1.x
        from numpy.core.multiarray import _reconstruct  # type: ignore[no-redef]
    return [_reconstruct, np.ndarray, np.dtype, type(np.dtype(np.uint32))]


class CheckpointError(ValueError):
    """A file that is not a checkpoint this code reads safely; the message names the file."""


def save_checkpoint(path: str | os.PathLike[str], state: dict[str, Any]) -> Path:
    """Write ``state`` atomically with ``torch.save``, after checking it loads with ``weights_only``.

    The check (a load of the bytes just made) keeps any object that the restricted unpickler would
    refuse out of our own checkpoints, so what we write, we can read back safely.
    """
    buf = io.BytesIO()
    torch.save(state, buf)
    data = buf.getbuffer()
    try:
        torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as e:
        raise TypeError(f"{path}: checkpoint state holds an object that weights_only loading refuses ({e})") from None
    return atomic_write_bytes(path, data)


#: Words of torch's own advice in its refusal (to load the file with the unsafe unpickler, which is
#: exactly what must not be done with a file that is refused): those lines are left out.
_TORCH_ADVICE = ("weights_only", "weights only", "file an issue", "documentation", "pytorch.org")


def _unpickler_detail(text: str) -> str:
    """What torch's UnpicklingError says is wrong, without its advice to load the file unsafely."""
    lines = [line.strip() for line in text.splitlines() if line.strip()]
    kept = [line for line in lines if not any(k in line.lower() for k in _TORCH_ADVICE)]
    return "; ".join(kept)[:200] or "its pickle holds what weights-only loading refuses"


def _is_refusal(text: str) -> bool:
    """Whether torch refused something a pickle may hold (a global, or a real pickle opcode such as
    a plain pickle's FRAME) rather than failed on bytes that are no pickle."""
    if "global" in text.lower():
        return True
    m = re.search(r"Unsupported operand (\d+)", text)
    return m is not None and int(m.group(1)) < 256 and chr(int(m.group(1))) in pickletools.code2op


def read_checkpoint(path: str | os.PathLike[str]) -> Any:
    """``torch.load(path, weights_only=True)`` on the CPU; CheckpointError naming the file otherwise.

    A file whose pickle names anything but tensors and plain containers is refused without running
    it; a truncated or foreign file is reported as unreadable.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such checkpoint")
    try:
        with torch.serialization.safe_globals(_numpy_array_globals()):
            return torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as e:
        detail = _unpickler_detail(str(e))
        if not _is_refusal(str(e)):  # not a refused object: a file that is no pickle at all
            raise CheckpointError(f"{path}: not a readable torch checkpoint (UnpicklingError: {detail})") from None
        raise CheckpointError(
            f"{path}: refused: the file holds objects other than tensors, numbers, strings, lists and dicts, "
            f"which could run code when loaded ({detail[:200]}). Only load checkpoints made by scan-train") from None
    except Exception as e:  # torch raises many kinds for truncated or foreign files
        raise CheckpointError(f"{path}: not a readable torch checkpoint ({type(e).__name__}: {str(e)[:200]})") from None


def load_training_checkpoint(path: str | os.PathLike[str]) -> dict[str, Any]:
    """A training checkpoint written by ``scan-train`` (format and version checked)."""
    ckpt = read_checkpoint(path)
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{path}: not a SCAN training checkpoint")
    if ckpt.get("version") != CHECKPOINT_VERSION:
        raise CheckpointError(f"{path}: checkpoint version {ckpt.get('version')}, this code reads {CHECKPOINT_VERSION}")
    return ckpt


def _state_dict_of(ckpt: Any, path: Path, *, bare_ok: bool) -> dict[str, torch.Tensor]:
    if isinstance(ckpt, dict) and ("model" in ckpt or "state_dict" in ckpt):
        state = ckpt.get("model", ckpt.get("state_dict"))
    elif bare_ok and isinstance(ckpt, dict) and ckpt and all(isinstance(v, torch.Tensor) for v in ckpt.values()):
        state = ckpt
    else:
        raise CheckpointError(f"{path}: not a SCAN checkpoint (expected a dict with 'model' and 'config')")
    if not isinstance(state, dict) or not all(isinstance(k, str) and isinstance(v, torch.Tensor)
                                              for k, v in state.items()):
        raise CheckpointError(f"{path}: its 'model' entry is not a state dict of named tensors")
    return {k.removeprefix("module."): v for k, v in state.items()}


def load_model_weights(path: str | os.PathLike[str]) -> dict[str, torch.Tensor]:
    """The model state dict (name → tensor, DDP's ``module.`` prefix removed) of any checkpoint kind.

    For fine-tuning (``scan-train --init-weights``) and export: a training checkpoint, a weights
    file like ``models/scan_default.pt``, or a bare state dict.
    """
    path = Path(path)
    return _state_dict_of(read_checkpoint(path), path, bare_ok=True)


def checkpoint_config(path: str | os.PathLike[str]) -> tuple[dict[str, Any], dict[str, torch.Tensor]]:
    """(model config dict, state dict) of a checkpoint that carries its config (training or weights file)."""
    path = Path(path)
    ckpt = read_checkpoint(path)
    if not isinstance(ckpt, dict) or not isinstance(ckpt.get("config"), dict):
        raise CheckpointError(f"{path}: not a SCAN checkpoint (expected a dict with 'model' and 'config')")
    return ckpt["config"], _state_dict_of(ckpt, path, bare_ok=False)


def load_weights_into(model: torch.nn.Module, state: dict[str, torch.Tensor], path: str | os.PathLike[str]) -> None:
    """``model.load_state_dict(state)`` (strict); ValueError naming ``path`` when the weights do not fit."""
    try:
        model.load_state_dict(state)
    except RuntimeError as e:
        raise ValueError(f"{path}: its weights do not fit the model config ({e})") from None


def load_model(path: str | os.PathLike[str]) -> ScanModel:
    """The ``ScanModel`` a checkpoint that carries its config describes (training checkpoint or
    weights file), in eval mode on the CPU: the one loader of a trained model (export, evaluation).

    The attention's redraw schedule, training state only, is restored by resuming, not here.
    Raises ValueError (CheckpointError) naming the file when it is not a SCAN checkpoint.
    """
    config_dict, state = checkpoint_config(path)
    try:
        config = ScanConfig.from_dict(config_dict)
    except (TypeError, ValueError) as e:
        raise CheckpointError(f"{path}: the checkpoint's config is not valid ({e})") from None
    model = ScanModel(config)
    load_weights_into(model, state, path)
    return model.eval()


def numpy_rng_state() -> dict[str, Any]:
    """numpy's global RNG state as plain numbers (its own form holds an ndarray, which weights_only refuses)."""
    name, key, pos, has_gauss, gauss = np.random.get_state(legacy=True)
    return {"bit_generator": str(name), "key": [int(k) for k in key], "pos": int(pos),
            "has_gauss": int(has_gauss), "gauss": float(gauss)}


def set_numpy_rng_state(state: dict[str, Any] | tuple) -> None:
    """Inverse of ``numpy_rng_state`` (also takes numpy's own tuple, as older checkpoints hold it)."""
    if isinstance(state, tuple):
        np.random.set_state(state)
        return
    np.random.set_state((state["bit_generator"], np.asarray(state["key"], np.uint32), int(state["pos"]),
                         int(state["has_gauss"]), float(state["gauss"])))
