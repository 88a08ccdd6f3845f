"""Run files (atomic HDF5 record of a simulation) and PNG plots of them.

:mod:`torchsph.io.plots` needs matplotlib (the ``viz`` extra) only when a
plot function is called.
"""

from __future__ import annotations

from torchsph.io.plots import plot_curves, plot_frame, plot_front
from torchsph.io.runfile import Frame, RunFile, RunFileWriter, read_run_file

__all__ = [
    "Frame",
    "RunFile",
    "RunFileWriter",
    "read_run_file",
    "plot_frame",
    "plot_front",
    "plot_curves",
]
