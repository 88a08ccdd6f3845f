"""Run files (atomic HDF5 record of a simulation; ``Frame`` is ``torchsph.trajectory.Frame``), resumable
output (:mod:`torchsph.io.resume`), their XDMF index for ParaView, VTU frames,
PNG plots and GIF/MP4 animations.

:mod:`torchsph.io.plots` and :mod:`torchsph.io.render` need matplotlib (the ``viz`` extra), and
``write_vtu`` needs meshio, only when called.
"""

from __future__ import annotations

from torchsph.io.plots import plot_curves, plot_frame, plot_front
from torchsph.io.render import render_run
from torchsph.io.runfile import RunFile, RunFileFrames, RunFileWriter, read_run_file
from torchsph.io.xdmf import write_vtu, write_xdmf
from torchsph.trajectory import Frame

__all__ = [
    "Frame",
    "RunFile",
    "RunFileFrames",
    "RunFileWriter",
    "read_run_file",
    "plot_frame",
    "plot_front",
    "plot_curves",
    "render_run",
    "write_xdmf",
    "write_vtu",
]
