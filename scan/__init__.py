"""SCAN: Sparse Cross-scale Attention Network for LiDAR panoptic segmentation.

``import scan`` never imports torch: the torch model is loaded on first use of ``build_model``.
"""

from __future__ import annotations

from typing import Any

from scan.runtime.config import ScanConfig

__version__ = "0.1.0"
__all__ = ["ScanConfig", "build_model", "__version__"]


def build_model(config: ScanConfig | None = None) -> Any:
    """Build the torch SCAN model (``scan.model.ScanModel``) for ``config`` (default: the paper's)."""
    from scan.model import ScanModel

    return ScanModel(config or ScanConfig.paper())
