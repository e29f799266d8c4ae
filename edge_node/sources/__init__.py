"""Frame sources for an edge: the synthetic room renderer, TUM-layout folders, and the registry.

Live streams (cameras, RGB-D devices, a replay paced at the recorded rate) are in
:mod:`edge_node.sources.live` (``open_live("camera:0" | "realsense" | "k4a" | "replay:PATH@RATE")``).

``open_source("synthetic:room-noisy", start=0, stop=120)`` or ``open_source("/data/7scenes")``
returns a :class:`FrameSource`; every source yields :class:`RGBDFrame` objects with RGB uint8
colour, float32 depth in metres (0 = none) and, where known, the ground-truth ``T_world_cam``.
Importing this package registers the built-in sources.
"""

from .base import (
    FrameSource,
    Intrinsics,
    RGBDFrame,
    SourceError,
    available_sources,
    contiguous_parts,
    open_source,
    register_source,
    resolve_slice,
)
from .live import (
    AzureKinectSource,
    LiveSource,
    OpenCVCameraSource,
    PacedReplaySource,
    RealSenseSource,
    open_live,
)
from .synthetic import PRESETS, SyntheticConfig, SyntheticSource, kinect_depth_sigma_m, trajectory
from .tum import TumFolderSource, read_tum_trajectory, write_tum_folder, write_tum_trajectory
from .turntable import BUILTIN_OBJECTS, TurntableConfig, TurntableSource

__all__ = [
    "BUILTIN_OBJECTS",
    "PRESETS",
    "AzureKinectSource",
    "FrameSource",
    "Intrinsics",
    "LiveSource",
    "OpenCVCameraSource",
    "PacedReplaySource",
    "RGBDFrame",
    "RealSenseSource",
    "SourceError",
    "SyntheticConfig",
    "SyntheticSource",
    "TumFolderSource",
    "TurntableConfig",
    "TurntableSource",
    "available_sources",
    "contiguous_parts",
    "kinect_depth_sigma_m",
    "open_live",
    "open_source",
    "read_tum_trajectory",
    "register_source",
    "resolve_slice",
    "trajectory",
    "write_tum_folder",
    "write_tum_trajectory",
]
