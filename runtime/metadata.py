"""The metadata an exported SCAN model carries, and its validation (numpy + onnxruntime side).

The exporter writes one JSON document under the ``metadata_props`` key ``METADATA_KEY``; the
``Predictor`` reads it back with onnxruntime, rebuilds the ``ScanConfig`` from it and refuses a
model whose contract it does not speak.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Any

from .config import ScanConfig
from .contract import CONTRACT_VERSION, input_names, output_names

METADATA_KEY = "scan_lps"


class ModelContractError(ValueError):
    """An ONNX file that is not a SCAN model this runtime can run; the message says what differs."""


@dataclass(frozen=True)
class ModelMetadata:
    """What a model file says about itself."""

    contract_version: int
    config: ScanConfig
    raw: dict[str, Any]

    @property
    def class_names(self) -> list[str]:
        """Class names by learning id (index 0 = unlabeled)."""
        return list(self.raw.get("class_tables", {}).get("names", []))


def parse_metadata(text: str | None, *, source: str) -> ModelMetadata:
    """Parse and validate the JSON metadata of a model file named ``source`` (for messages)."""
    if text is None:
        raise ModelContractError(f"{source}: not a SCAN model: no '{METADATA_KEY}' entry in its metadata")
    try:
        raw = json.loads(text)
    except json.JSONDecodeError as e:
        raise ModelContractError(f"{source}: metadata '{METADATA_KEY}' is not valid JSON ({e})") from e
    if not isinstance(raw, dict):
        raise ModelContractError(f"{source}: metadata '{METADATA_KEY}' is not a JSON object")
    version = raw.get("contract_version")
    if version != CONTRACT_VERSION:
        raise ModelContractError(
            f"{source}: graph contract version {version!r}, but this runtime speaks version "
            f"{CONTRACT_VERSION}; re-export the model with this package's scan-export")
    try:
        config = ScanConfig.from_dict(raw["config"])
    except (KeyError, TypeError, ValueError) as e:
        raise ModelContractError(f"{source}: metadata has no valid model config ({e})") from e
    return ModelMetadata(contract_version=version, config=config, raw=raw)


def check_graph_io(got_inputs: list[str], got_outputs: list[str], config: ScanConfig, *, source: str) -> None:
    """Raise ModelContractError when a graph's input/output names differ from the contract's."""
    want_in, want_out = input_names(config), output_names(config)
    if got_inputs != want_in:
        missing = [n for n in want_in if n not in got_inputs]
        extra = [n for n in got_inputs if n not in want_in]
        raise ModelContractError(
            f"{source}: graph inputs differ from contract v{CONTRACT_VERSION}: missing {missing[:5]}"
            f"{'…' if len(missing) > 5 else ''}, unexpected {extra[:5]}{'…' if len(extra) > 5 else ''}"
            + ("" if missing or extra else ", same names in another order"))
    if got_outputs[: len(want_out)] != want_out:
        raise ModelContractError(f"{source}: graph outputs {got_outputs}, contract wants {want_out}")
