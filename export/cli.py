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
@click.option("--verify", is_flag=True, help="Fail unless torch and onnxruntime agree within the parity tolerances.")
@click.option("--verify-scan", type=click.Path(exists=True, dir_okay=False, path_type=Path), multiple=True,
              help="A real scan to include in --verify (repeatable; .bin, .pcd.bin, .pcd, .ply or .npy).")
@scan_format_option("Format of the --verify-scan files")
@verbosity_options
@version_option("scan-export", torch=True)
def main(checkpoint: Path | None, random_init: bool, preset: str, seed: int, output: Path, verify: bool,
         verify_scan: tuple[Path, ...], input_format: str | None, verbose: int, quiet: bool) -> None:
    """Export the SCAN inference graph (backbone, attention, the three inference heads) to ONNX."""
    setup_logging(verbose, quiet)
    require_extra("scan-export", "export", ["torch", "onnx", "onnxscript"])
    import onnx
    import torch

    quiet_export_warnings()

    from scan.export.onnx_export import export_onnx, load_checkpoint, verify_parity
    from scan.model import ScanModel
    from scan.runtime.config import ScanConfig
    from scan.runtime.io import ScanFileError, read_scan

    if (checkpoint is None) == (not random_init):
        raise click.UsageError("give exactly one of --checkpoint CKPT or --random-init")
    t0 = time.perf_counter()
    if checkpoint is not None:
        try:
            model, sha = load_checkpoint(checkpoint)
        except (OSError, ValueError) as e:
            raise click.ClickException(str(e)) from e
    else:
        torch.manual_seed(seed)
        model, sha = ScanModel(ScanConfig.preset(preset)).eval(), None
    source = f"checkpoint {checkpoint}" if checkpoint else f"random init ({preset})"
    click.echo(f"exporting {source} → {output}")
    try:
        export_onnx(model, output, checkpoint_sha256=sha)
    except (RuntimeError, ValueError, OSError, onnx.checker.ValidationError) as e:
        # RuntimeError covers torch's exporter errors and export_onnx's graph-rule violations.
        raise click.ClickException(f"export failed: {type(e).__name__}: {e}") from e
    click.echo(f"wrote {output} ({output.stat().st_size / 1e6:.1f} MB) in {time.perf_counter() - t0:.0f} s")
    if verify:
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
            output.unlink(missing_ok=True)
            click.echo(f"error: torch and onnxruntime disagree beyond the tolerances; removed {output}", err=True)
            sys.exit(1)


if __name__ == "__main__":
    main()
