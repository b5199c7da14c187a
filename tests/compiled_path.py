"""Whether the tests of the compiled paths run: skip where their C extension was not built, but fail
under ``SCAN_LPS_REQUIRE_COMPILED=1`` (CI sets it, so a broken build cannot pass as skips)."""

from __future__ import annotations

import os

import pytest

from scan.runtime import cleanup
from scan.runtime.preprocess import compiled_available

REQUIRE_VAR = "SCAN_LPS_REQUIRE_COMPILED"
MISSING = "the compiled pre-processing's C extension (scan.runtime._preprocess_c) was not built"
MISSING_SEARCHES = "the compiled post-processing searches' C extension (scan.runtime._postprocess_c) was not built"


def _require(available: bool, missing: str, module_level: bool) -> None:
    if available:
        return
    if os.environ.get(REQUIRE_VAR) == "1":
        pytest.fail(f"{missing}, and {REQUIRE_VAR}=1 requires it", pytrace=False)
    pytest.skip(f"{missing} (no C compiler at install?): only the numpy path", allow_module_level=module_level)


def require_compiled(*, module_level: bool = False) -> None:
    """Return where the compiled pre-processing can run; else fail (``SCAN_LPS_REQUIRE_COMPILED=1``) or skip."""
    _require(compiled_available(), MISSING, module_level)


def require_compiled_searches() -> None:
    """Return where the compiled post-processing searches can run; else fail or skip as above."""
    _require(cleanup.compiled_available(), MISSING_SEARCHES, False)
