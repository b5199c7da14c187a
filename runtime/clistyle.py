"""The one command-line style of the seven ``scan-*`` commands (click only, no torch).

Every command uses ``CONTEXT`` (``-h/--help``, defaults shown), ``version_option`` (``--version``),
``verbosity_options`` (``-v/--verbose``, ``-q/--quiet``) with ``setup_logging``, ``scan_format_option``
(``--format``, for every command that reads scans, over the one reader table), ``AliasOption``
for an output path's ``-o/--output`` with an old spelling kept as a hidden alias, ``require_extra``
before it needs an optional dependency, ``plural`` in its messages, and ``progressbar`` (hidden when
quiet or when the stream is not a terminal, so a log file gets no bare label line).
"""

from __future__ import annotations

import importlib.metadata
import importlib.util
import logging
import sys
from typing import Any, Callable, Iterable, Sequence

import click

__all__ = ["CONTEXT", "AliasOption", "version_option", "verbosity_options", "setup_logging", "scan_format_option",
           "require_extra", "plural", "progressbar", "versions"]

#: click context settings of every command.
CONTEXT: dict[str, Any] = {"help_option_names": ["-h", "--help"], "show_default": True, "max_content_width": 100}


def versions(*, torch: bool = False) -> str:
    """'scan-lps X, onnxruntime Y, numpy Z[, torch T]' from the installed distributions (nothing is
    imported); torch is named when ``torch`` is set or it is already imported."""
    def version(dist: str) -> str:
        try:
            return importlib.metadata.version(dist)
        except importlib.metadata.PackageNotFoundError:
            return "not installed"

    parts = [f"scan-lps {version('scan-lps')}", f"onnxruntime {version('onnxruntime')}",
             f"numpy {version('numpy')}"]
    if torch or "torch" in sys.modules:
        parts.append(f"torch {version('torch')}")
    return ", ".join(parts)


def version_option(prog: str, *, torch: bool = False) -> Callable:
    """``--version``: print ``prog`` with the package, onnxruntime, numpy (and torch) versions; exit."""
    def show(ctx: click.Context, param: click.Parameter, value: bool) -> None:
        if value and not ctx.resilient_parsing:
            click.echo(f"{prog}: {versions(torch=torch)}")
            ctx.exit()

    return click.option("--version", is_flag=True, expose_value=False, is_eager=True, callback=show,
                        help="Show the versions of scan-lps, onnxruntime, numpy" + (" and torch" if torch else "")
                        + " and exit.")


def verbosity_options(f: Callable) -> Callable:
    """``-v/--verbose`` (repeatable: INFO, then DEBUG) and ``-q/--quiet`` (errors only, no progress)."""
    f = click.option("-q", "--quiet", is_flag=True, help="Print only errors and the result; no progress bar.")(f)
    return click.option("-v", "--verbose", count=True, show_default=False, help="Log more: -v info, -vv debug.")(f)


def setup_logging(verbose: int, quiet: bool, *, fmt: str = "%(levelname)s %(name)s: %(message)s") -> None:
    """Log level from the verbosity options: ERROR when quiet, else WARNING / INFO / DEBUG for 0 / 1 / 2+ -v."""
    if quiet and verbose:
        raise click.UsageError("give -v/--verbose or -q/--quiet, not both")
    level = logging.ERROR if quiet else (logging.WARNING, logging.INFO, logging.DEBUG)[min(verbose, 2)]
    logging.basicConfig(level=level, format=fmt, force=True)


def scan_format_option(what: str = "Input scan format") -> Callable:
    """``--format FORMAT`` (dest ``input_format``, None when absent): a name of
    ``scan.runtime.io.SCAN_FORMATS``, which every command that reads scans passes to ``read_scan``."""
    from .io import SCAN_FORMATS

    suffixes = ", ".join(f"{s} {f.name}" for f in SCAN_FORMATS.values() for s in f.suffixes)
    return click.option("--format", "input_format", type=click.Choice(sorted(SCAN_FORMATS)), default=None,
                        help=f"{what} [default: from each file's name: {suffixes}].")


class AliasOption(click.Option):
    """An option with extra spellings that work but stay out of ``--help`` (``hidden_aliases``)."""

    def __init__(self, param_decls: Sequence[str], *, hidden_aliases: Sequence[str] = (), **kwargs: Any) -> None:
        super().__init__(list(param_decls) + list(hidden_aliases), **kwargs)
        self.hidden_aliases = tuple(hidden_aliases)

    def get_help_record(self, ctx: click.Context) -> tuple[str, str] | None:
        shown = self.opts
        self.opts = [o for o in shown if o not in self.hidden_aliases]
        try:
            return super().get_help_record(ctx)
        finally:
            self.opts = shown


def require_extra(command: str, extra: str, modules: Sequence[str]) -> None:
    """Stop with an install hint unless every module in ``modules`` can be imported (checked
    without importing): ``scan-export needs torch, which is not installed: pip install 'scan-lps[export]'``."""
    missing = [m for m in modules if importlib.util.find_spec(m) is None]
    if missing:
        raise click.ClickException(
            f"{command} needs {' and '.join(missing)}, which {'is' if len(missing) == 1 else 'are'} not "
            f"installed: pip install 'scan-lps[{extra}]'")


def plural(n: int, word: str, many: str | None = None) -> str:
    """'1 scan', '2 scans', '0 scans' (``many`` for irregular plurals)."""
    return f"{n} {word if n == 1 else (many or word + 's')}"


def progressbar(iterable: Iterable | None = None, *, length: int | None = None, label: str, quiet: bool = False,
                file: Any = None, **kwargs: Any) -> Any:
    """A click progress bar on ``file`` (default stderr), hidden when ``quiet`` or when ``file`` is not
    a terminal: click would print its label alone there, a bare line in every log."""
    file = file if file is not None else sys.stderr
    tty = bool(getattr(file, "isatty", lambda: False)())
    return click.progressbar(iterable, length=length, label=label, file=file, hidden=quiet or not tty, **kwargs)
