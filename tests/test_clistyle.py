"""One CLI style for the seven commands (runtime/clistyle.py): --version, -v/-q, -o/--output with hidden
old spellings, help on every option, extras checked first, plurals, no bare progress line."""

from __future__ import annotations

import importlib.util
import re

import click
import pytest
from click.testing import CliRunner

import scan

from scan.runtime import clistyle
from scan.runtime.clistyle import AliasOption, plural, require_extra


def commands() -> dict[str, click.Command]:
    from scan import eval_cli, synth_cli, train_cli
    from scan.export import bench, cli as export_cli
    from scan.runtime import cli as infer_cli
    from scan.runtime.viz import cli as render_cli

    return {"scan-infer": infer_cli.main, "scan-export": export_cli.main, "scan-synth": synth_cli.main,
            "scan-train": train_cli.main, "scan-eval": eval_cli.main, "scan-bench": bench.main,
            "scan-render": render_cli.main}


@pytest.mark.parametrize("name", ["scan-infer", "scan-export", "scan-synth", "scan-train", "scan-eval", "scan-bench",
                                  "scan-render"])
def test_every_command_has_version_verbosity_and_help_on_every_option(name):
    cmd = commands()[name]
    r = CliRunner().invoke(cmd, ["--version"])
    # The installed distribution's version is the package's own (pyproject reads scan.__version__).
    assert r.exit_code == 0 and re.match(rf"{name}: scan-lps {re.escape(scan.__version__)}, onnxruntime \S+, "
                                         r"numpy \S+", r.output), r.output
    if name in ("scan-export", "scan-train"):
        assert "torch" in r.output
    opts = {o: p for p in cmd.params if isinstance(p, click.Option) for o in p.opts}
    assert {"-v", "--verbose", "-q", "--quiet", "--version"} <= opts.keys()
    for p in cmd.params:
        if isinstance(p, click.Option):
            assert p.help, f"{name} {p.opts} has no help text"
    assert cmd.context_settings.get("show_default") is True
    r = CliRunner().invoke(cmd, ["--help"])
    assert r.exit_code == 0 and "--out " not in r.output and "--json" not in r.output
    assert "-o, --output" in r.output


def test_old_spellings_still_work_but_are_hidden():
    @click.command(context_settings=clistyle.CONTEXT)
    @click.option("-o", "--output", cls=AliasOption, hidden_aliases=("--out",), help="Where.")
    def cmd(output):
        click.echo(f"got {output}")

    for flag in ("-o", "--output", "--out"):
        r = CliRunner().invoke(cmd, [flag, "x"])
        assert r.output == "got x\n"
    r = CliRunner().invoke(cmd, ["--help"])
    assert "-o, --output TEXT" in r.output and "--out " not in r.output


def test_plural():
    assert [plural(n, "scan") for n in (0, 1, 2)] == ["0 scans", "1 scan", "2 scans"]
    assert plural(1, "process", "processes") == "1 process" and plural(3, "process", "processes") == "3 processes"


def test_require_extra_names_the_extra(monkeypatch):
    require_extra("scan-x", "export", ["json"])  # present: nothing happens
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda m, *a: None if m in ("torch", "onnx") else real(m, *a))
    with pytest.raises(click.ClickException) as e:
        require_extra("scan-export", "export", ["torch", "onnx", "json"])
    assert e.value.message == ("scan-export needs torch and onnx, which are not installed: "
                               "pip install 'scan-lps[export]'")


@pytest.mark.parametrize("name, args, who, extra, module", [
    ("scan-export", ["--random-init", "-o", "x.onnx"], "scan-export", "export", "torch"),
    ("scan-train", ["--data", ".", "-o", "run"], "scan-train", "train", "torch"),
    ("scan-bench", ["--config", "small"], "scan-bench --config", "export", "torch"),
])
def test_commands_check_their_extra_before_working(monkeypatch, tmp_path, name, args, who, extra, module):
    from scan.export import bench

    def must_not_run(*a, **k):
        raise AssertionError("ran before checking its extra")

    monkeypatch.setattr(bench, "run_benchmark", must_not_run)
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda m, *a: None if m == module else real(m, *a))
    monkeypatch.chdir(tmp_path)
    r = CliRunner().invoke(commands()[name], args)
    assert r.exit_code == 1, r.output
    assert f"{who} needs {module}" in r.output and f"pip install 'scan-lps[{extra}]'" in r.output
    assert "Traceback" not in r.output


def test_progress_bar_leaves_no_bare_line_off_a_terminal(tmp_path):
    """CliRunner's streams are no terminal: no 'label' line (click would print it alone there)."""
    from scan.synth_cli import main as synth_main

    r = CliRunner().invoke(synth_main, [str(tmp_path / "d"), "--sequences", "08", "--frames", "1"])
    assert r.exit_code == 0, r.output
    assert r.output.splitlines()[0].startswith("wrote 1 scan,"), r.output
    r = CliRunner().invoke(synth_main, ["-o", str(tmp_path / "e"), "--frames", "1", "-q"])
    assert r.exit_code == 0 and (tmp_path / "e" / "sequences" / "00" / "velodyne" / "000000.bin").is_file()
    r = CliRunner().invoke(synth_main, [str(tmp_path / "f"), "-o", str(tmp_path / "g")])
    assert r.exit_code == 2 and "give the output folder once" in r.output


def test_scan_export_quiets_torch_deprecation_warnings_and_exporter_notices(monkeypatch):
    import logging
    import sys
    import warnings

    from scan.export.cli import quiet_export_warnings

    monkeypatch.setattr(sys, "warnoptions", [])
    logger = logging.getLogger("torch.onnx")
    old_level = logger.level
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            quiet_export_warnings()
            warnings.warn("`isinstance(treespec, LeafSpec)` is deprecated", FutureWarning, stacklevel=2)
            warnings.warn("a real problem", RuntimeWarning, stacklevel=2)
        assert [str(w.message) for w in caught] == ["a real problem"]
        assert not logging.getLogger("torch.onnx._internal.exporter._registration").isEnabledFor(logging.WARNING)
    finally:
        logger.setLevel(old_level)
