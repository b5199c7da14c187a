"""scan.runtime: the torch-free deployment runtime (numpy + onnxruntime).

Nothing here imports torch. Heavy pieces (``Predictor``) are imported lazily so that
``import scan.runtime`` stays cheap.
"""

from __future__ import annotations

from typing import Any

from .config import ScanConfig

__all__ = ["ScanConfig", "Predictor", "PanopticResult"]


def __getattr__(name: str) -> Any:
    if name in ("Predictor", "PanopticResult"):
        from . import predictor

        return getattr(predictor, name)
    raise AttributeError(f"module 'scan.runtime' has no attribute {name!r}")
