"""Dataset readers; all yield :class:`~stdloc.data.frames.Frame` records."""

from stdloc.data.frames import SPLITS, Frame, PointCloud, Scene

__all__ = ["SPLITS", "Frame", "PointCloud", "Scene"]
