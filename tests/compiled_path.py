"""Whether the tests of the compiled pre-processing run: skip where its C extension was not built,
but fail under ``SCAN_LPS_REQUIRE_COMPILED=1`` (CI sets it, so a broken build cannot pass as skips)."""

from __future__ import annotations

import os

import pytest

from scan.runtime.preprocess import compiled_available

REQUIRE_VAR = "SCAN_LPS_REQUIRE_COMPILED"
MISSING = "the compiled pre-processing's C extension (scan.runtime._preprocess_c) was not built"


def require_compiled(*, module_level: bool = False) -> None:
    """Return where the compiled path can run; else fail (``SCAN_LPS_REQUIRE_COMPILED=1``) or skip."""
    if compiled_available():
        return
    if os.environ.get(REQUIRE_VAR) == "1":
        pytest.fail(f"{MISSING}, and {REQUIRE_VAR}=1 requires it", pytrace=False)
    pytest.skip(f"{MISSING} (no C compiler at install?): only the numpy path", allow_module_level=module_level)
