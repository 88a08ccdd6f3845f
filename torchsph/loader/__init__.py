"""Training-side reading: LagrangeBench/gns windows and frame-unit replay integration.

Data flow: ``{split}.h5`` / ``{split}.npz`` -> :class:`TrajectoryDataset` -> samples
``[N, L, d]`` -> (model) -> :func:`rollout_accelerations`.
"""

from torchsph.loader.kinematics import (
    rollout_accelerations,
    semi_implicit_euler_frame_step,
    target_acceleration,
    window_accelerations,
)
from torchsph.loader.windows import (
    FileLayout,
    GNSWindow,
    TrajectoryDataset,
    TrajectoryWindow,
    WindowMode,
    WindowSpan,
    gns_window_spans,
    lagrangebench_window_spans,
)

__all__ = [
    "TrajectoryDataset",
    "TrajectoryWindow",
    "GNSWindow",
    "WindowMode",
    "FileLayout",
    "WindowSpan",
    "lagrangebench_window_spans",
    "gns_window_spans",
    "window_accelerations",
    "target_acceleration",
    "semi_implicit_euler_frame_step",
    "rollout_accelerations",
]
