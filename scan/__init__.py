"""SCAN: Sparse Cross-scale Attention Network for LiDAR panoptic segmentation.

``import scan`` never imports torch: the torch model is ``scan.model.ScanModel``.
"""

from __future__ import annotations

from scan.runtime.config import ScanConfig

__version__ = "0.1.0"
__all__ = ["ScanConfig", "__version__"]
