"""``scan-export``: a trained checkpoint (or a random initialisation) → one ONNX file."""

from __future__ import annotations

import logging
import sys
import time
import warnings
from pathlib import Path

import click

from scan.runtime.clistyle import (CONTEXT, require_extra, scan_format_option, setup_logging, verbosity_options,
                                   version_option)


def quiet_export_warnings() -> None:
    """Silence the deprecation notices torch and torchvision print while exporting (they concern
    their own internals, not this model); -W or PYTHONWARNINGS still shows them."""
    if not sys.warnoptions:
        warnings.filterwarnings("ignore", category=FutureWarning)
        warnings.filterwarnings("ignore", category=DeprecationWarning)
        warnings.filterwarnings("ignore", category=UserWarning, module=r"torch(vision)?(\.|$)")
    if not logging.getLogger().isEnabledFor(logging.INFO):
        # "torchvision is not installed. Skipping torchvision::nms" and the like: torch's exporter
        # logs them at WARNING for operators this model never uses.
        logging.getLogger("torch.onnx").setLevel(logging.ERROR)


@click.command(context_settings=CONTEXT)
@click.option("--checkpoint", type=click.Path(dir_okay=False, path_type=Path),
              help="Checkpoint with its config: scan-train's checkpoint.pt or a weights file such as "
                   "models/scan_default.pt.")
@click.option("--random-init", is_flag=True, help="Export a randomly initialised model (for tests and benchmarks).")
@click.option("--config", "preset", type=click.Choice(["paper", "small"]), default="paper", show_default=True,
              help="Config preset for --random-init.")
@click.option("--seed", type=int, default=0, show_default=True, help="Seed of --random-init.")
@click.option("-o", "--output", type=click.Path(dir_okay=False, path_type=Path), required=True,
              help="ONNX file to write.")
@click.option("--verify", is_flag=True,
              help="Fail unless torch and onnxruntime agree within the parity tolerances; the figures are embedded "
                   "as the model's parity section.")
@click.option("--verify-scan", type=click.Path(exists=True, dir_okay=False, path_type=Path), multiple=True,
              help="A real scan to include in --verify (repeatable; .bin, .pcd.bin, .pcd, .ply or .npy).")
@scan_format_option("Format of the --verify-scan files")
@click.option("--training", "training_file", type=click.Path(exists=True, dir_okay=False, path_type=Path),
              help="JSON object saying what the model was trained on ('data', in words, at least) and how: "
                   "embedded as its training section (scan-infer --info prints it).")
@click.option("--evaluation", "evaluation_file", type=click.Path(exists=True, dir_okay=False, path_type=Path),
              help="scan-eval results of these weights (set name → scan-eval -o result, as "
                   "models/scan_default_eval.json): their summary figures are embedded as its evaluation section.")
@click.option("--metadata-only", is_flag=True,
              help="Keep the graph and weights of the existing -o file, exported from --checkpoint, and rewrite "
                   "only its metadata (--training, --evaluation, --verify's parity; the config's current field names).")
@verbosity_options
@version_option("scan-export", torch=True)
def main(checkpoint: Path | None, random_init: bool, preset: str, seed: int, output: Path, verify: bool,
         verify_scan: tuple[Path, ...], input_format: str | None, training_file: Path | None,
         evaluation_file: Path | None, metadata_only: bool, verbose: int, quiet: bool) -> None:
    """Export the SCAN inference graph (backbone, attention, the three inference heads) to ONNX."""
    setup_logging(verbose, quiet)
    require_extra("scan-export", "export", ["torch", "onnx", "onnxscript"])
    quiet_export_warnings()

    from scan.export.model_metadata import embed_metadata, parity_section

    if (checkpoint is None) == (not random_init):
        raise click.UsageError("give exactly one of --checkpoint CKPT or --random-init")
    if metadata_only and checkpoint is None:
        raise click.UsageError("--metadata-only needs --checkpoint: the weights the -o file was exported from")
    model, sha = _source_model(checkpoint, preset, seed)
    sections = _given_sections(training_file, evaluation_file, sha)
    if metadata_only:
        _check_exported_from(output, checkpoint, sha)
    else:
        _export(model, output, sha, f"checkpoint {checkpoint}" if checkpoint else f"random init ({preset})")
    if verify:
        sections["parity"] = parity_section(_verify(model, output, verify_scan, input_format,
                                                    remove_on_failure=not metadata_only))
    if sections or metadata_only:
        try:
            embed_metadata(output, sections)
        except (OSError, ValueError, RuntimeError) as e:
            raise click.ClickException(str(e)) from e
        click.echo(f"wrote the metadata of {output}: {', '.join(sections) or 'config field names'}")


def _source_model(checkpoint: Path | None, preset: str, seed: int) -> tuple[object, str | None]:
    """(torch model in eval mode, its checkpoint's SHA-256 or None for a random initialisation)."""
    import torch

    from scan.export.onnx_export import load_checkpoint
    from scan.model import ScanModel
    from scan.runtime.config import ScanConfig

    if checkpoint is None:
        torch.manual_seed(seed)
        return ScanModel(ScanConfig.preset(preset)).eval(), None
    try:
        return load_checkpoint(checkpoint)
    except (OSError, ValueError) as e:
        raise click.ClickException(str(e)) from e


def _given_sections(training_file: Path | None, evaluation_file: Path | None, sha: str | None) -> dict:
    """The training and evaluation sections of --training and --evaluation (click error when bad)."""
    from scan.export.model_metadata import evaluation_section, read_json_object, training_section

    sections = {}
    try:
        if training_file is not None:
            sections["training"] = training_section(read_json_object(training_file), str(training_file))
        if evaluation_file is not None:
            sections["evaluation"] = evaluation_section(read_json_object(evaluation_file), str(evaluation_file), sha)
    except ValueError as e:
        raise click.ClickException(str(e)) from e
    return sections


def _check_exported_from(output: Path, checkpoint: Path, sha: str | None) -> None:
    """Click error unless the model file ``output`` records ``checkpoint``'s SHA-256."""
    from scan.runtime.metadata import ModelContractError
    from scan.runtime.modelinfo import read_model_metadata

    try:
        raw, _, _ = read_model_metadata(output)
    except (OSError, ModelContractError) as e:
        raise click.ClickException(str(e)) from e
    if raw.get("checkpoint_sha256") != sha:
        raise click.ClickException(f"{output} was exported from the checkpoint with SHA-256 "
                                   f"{raw.get('checkpoint_sha256')}, not from {checkpoint} ({sha})")


def _export(model: object, output: Path, sha: str | None, source: str) -> None:
    import onnx

    from scan.export.onnx_export import export_onnx

    t0 = time.perf_counter()
    click.echo(f"exporting {source} → {output}")
    try:
        export_onnx(model, output, checkpoint_sha256=sha)
    except (RuntimeError, ValueError, OSError, onnx.checker.ValidationError) as e:
        # RuntimeError covers torch's exporter errors and export_onnx's graph-rule violations.
        raise click.ClickException(f"export failed: {type(e).__name__}: {e}") from e
    click.echo(f"wrote {output} ({output.stat().st_size / 1e6:.1f} MB) in {time.perf_counter() - t0:.0f} s")


def _verify(model: object, output: Path, verify_scan: tuple[Path, ...], input_format: str | None, *,
            remove_on_failure: bool) -> object:
    """The parity report of three synthetic scans and ``verify_scan``; exit 1 (removing a new file)
    when torch and onnxruntime disagree beyond the tolerances."""
    from scan.export.onnx_export import verify_parity
    from scan.runtime.io import ScanFileError, read_scan
    from scan.synth import generate_scan

    scans = [generate_scan(seed=9000 + i).points for i in range(3)]
    for p in verify_scan:
        try:
            scans.append(read_scan(p, input_format))
        except ScanFileError as e:
            raise click.ClickException(str(e)) from e
    report = verify_parity(model, output, scans)
    click.echo("parity: " + report.describe())
    if not report.ok:
        if remove_on_failure:
            output.unlink(missing_ok=True)
        click.echo("error: torch and onnxruntime disagree beyond the tolerances"
                   + (f"; removed {output}" if remove_on_failure else ""), err=True)
        sys.exit(1)
    return report


if __name__ == "__main__":
    main()
