"""The one way this package opens an ONNX SCAN model in onnxruntime: session options and metadata.

``Predictor`` and ``scan-bench`` both open their models here, so the benchmark times the sessions
users run.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import onnxruntime as ort
from onnxruntime.capi import onnxruntime_pybind11_state as _ort_errors

from .config import ScanConfig
from .metadata import (MAX_METADATA_CHARS, METADATA_KEY, ModelContractError, ModelLoadError, ModelMetadata,
                       check_channels, check_graph_io, check_graph_shapes, parse_metadata)
from .onnx_weights import initializer_shapes, metadata_sizes


#: What onnxruntime raises for a file it cannot load or a run that fails (its own types, none
#: derived from a builtin one; allocation failures are RuntimeException).
ORT_ERRORS = (_ort_errors.Fail, _ort_errors.InvalidArgument, _ort_errors.NoSuchFile, _ort_errors.InvalidProtobuf,
              _ort_errors.InvalidGraph, _ort_errors.NotImplemented, _ort_errors.RuntimeException, RuntimeError)


def session_options(threads: int | None = None, *, spin: bool = True,
                    profile_prefix: str | None = None) -> ort.SessionOptions:
    """onnxruntime options for a SCAN graph.

    threads: intra-op threads (None: onnxruntime's choice, all cores), with one inter-op thread.
    spin: let idle workers spin (onnxruntime's default, fastest on cores of its own); False makes
    them sleep at once. profile_prefix: write an onnxruntime profile under this prefix.
    """
    options = ort.SessionOptions()
    if threads is not None:
        if threads < 1:
            raise ValueError(f"threads must be >= 1, got {threads}")
        options.intra_op_num_threads = threads
        options.inter_op_num_threads = 1
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    if not spin:
        # onnxruntime's idle workers spin about 30 ms after every run, a core kept busy per scan;
        # sleeping at once gives it back to the rest of the stack for ~8 % more graph time
        # (measured on the real sample, paper config, 2 threads: 357 vs 330 ms, 2-core AVX-512 CPU).
        options.add_session_config_entry("session.intra_op.allow_spinning", "0")
        options.add_session_config_entry("session.inter_op.allow_spinning", "0")
    # Every size in this graph changes from scan to scan, so onnxruntime's memory pattern (a plan
    # cached per input shape) never gets reused; without it the peak memory of a scan drops by about
    # a third (918 → 564 MB resident on the real sample, paper config).
    options.enable_mem_pattern = False
    if profile_prefix is not None:
        options.enable_profiling = True
        options.profile_file_prefix = profile_prefix
    return options


def build_session(model: str | os.PathLike | bytes, *, threads: int | None = None, spin: bool = True,
                  providers: list[str] | None = None, profile_prefix: str | None = None) -> ort.InferenceSession:
    """An onnxruntime session on a model file (or serialized bytes) with ``session_options``.

    Raises ModelLoadError naming the file, with onnxruntime's message, when onnxruntime cannot load it.
    """
    src = model if isinstance(model, bytes) else str(model)
    options = session_options(threads, spin=spin, profile_prefix=profile_prefix)
    try:
        return ort.InferenceSession(src, options, providers=providers or ["CPUExecutionProvider"])
    except ORT_ERRORS as e:
        what = "the model bytes" if isinstance(model, bytes) else str(model)
        raise ModelLoadError(f"{what}: onnxruntime cannot load it ({type(e).__name__}: {e})") from e


def check_metadata_size(path: str | os.PathLike) -> None:
    """Refuse a file whose metadata holds a value no SCAN model needs, before onnxruntime loads it
    (it would hold the whole value in memory several times). UTF-8 has at most 4 bytes a character,
    so a value of more than 4 x ``MAX_METADATA_CHARS`` bytes is over the character limit."""
    try:
        sizes = metadata_sizes(path)
    except (ValueError, OSError):
        return  # not a protobuf this reader walks: onnxruntime says what is wrong with it
    limit = 4 * MAX_METADATA_CHARS
    for key, size in sizes.items():
        if size > limit:
            raise ModelContractError(f"{path}: metadata entry {key!r} is {size:,} bytes, more than the {limit:,} a "
                                     f"SCAN model's metadata can need; not loading the file")


@dataclass(frozen=True)
class ScanSession:
    """An onnxruntime session on a SCAN model and what the model says about itself."""

    session: ort.InferenceSession
    metadata: ModelMetadata

    @property
    def config(self) -> ScanConfig:
        return self.metadata.config


def open_model(path: str | os.PathLike, *, threads: int | None = None, spin: bool = True,
               providers: list[str] | None = None, profile_prefix: str | None = None) -> ScanSession:
    """Open a SCAN model file: the session (``build_session``) and its metadata, with the graph's
    names, output shapes and weight shapes checked against the config.

    Raises ModelLoadError when onnxruntime cannot load the file, ModelContractError naming the file when
    it is not a SCAN model this runtime speaks.
    """
    check_metadata_size(path)
    session = build_session(path, threads=threads, spin=spin, providers=providers, profile_prefix=profile_prefix)
    meta = parse_metadata(session.get_modelmeta().custom_metadata_map.get(METADATA_KEY), source=str(path))
    check_graph_io([i.name for i in session.get_inputs()], [o.name for o in session.get_outputs()],
                   meta.config, source=str(path), version=meta.contract_version)
    check_graph_shapes([(o.name, o.shape) for o in session.get_outputs()], meta.config, source=str(path))
    try:
        shapes = initializer_shapes(path)
    except (ValueError, OSError) as e:
        raise ModelContractError(f"{path}: cannot read the shapes of its weights ({e})") from e
    check_channels(shapes, meta.config, source=str(path))
    return ScanSession(session=session, metadata=meta)
