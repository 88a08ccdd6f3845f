"""Animations of run files: a GIF or MP4 of every frame (matplotlib, Agg canvas).

Like :mod:`torchsph.io.plots`, this needs matplotlib (the ``viz`` extra)
only when called, draws without :mod:`matplotlib.pyplot` and leaves the
process-wide backend alone.  GIFs are written with Pillow (a matplotlib
dependency); MP4s with ffmpeg, taken from the ``imageio-ffmpeg`` package
(also in the ``viz`` extra) or else from ``PATH``.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
from pathlib import Path
from typing import Any

import h5py
import numpy as np
from tqdm.auto import tqdm

from torchsph.io.plots import _AXIS_NAMES, _COLOR_FIELDS, _marker_area, _new_figure, frame_slice, view_axes
from torchsph.io.runfile import _attr_str

__all__ = ["render_run"]

logger = logging.getLogger(__name__)

_FORMATS = (".gif", ".mp4")
_FIELDS = ("position", "velocity", "pressure", "density")
#: Colour limits are these percentiles of the fluid values over all frames, so that a
#: few pressure spikes do not wash out the colour scale.
_COLOR_PERCENTILES = (1.0, 99.0)


def _ffmpeg_exe() -> str:
    """Path of an ffmpeg binary: imageio-ffmpeg's, else one on PATH."""
    try:
        import imageio_ffmpeg

        return imageio_ffmpeg.get_ffmpeg_exe()
    except (ImportError, RuntimeError):  # not installed, or its binary is missing
        exe = shutil.which("ffmpeg")
        if exe is None:
            raise RuntimeError(
                "MP4 output needs ffmpeg: pip install imageio-ffmpeg (in the `viz` extra) or put ffmpeg on PATH; "
                "or write a .gif instead"
            ) from None
        return exe


def _field_values(f: h5py.File, color_by: str, t: int) -> np.ndarray:
    """Colour values [N] of frame ``t``: ``|u|`` [m/s], ``p`` [Pa] or ``rho`` [kg/m^3]."""
    if color_by in ("velocity", "speed"):
        return np.linalg.norm(np.asarray(f["velocity"][t], dtype=np.float64), axis=1)
    return np.asarray(f[color_by][t], dtype=np.float64)


def render_run(
    run_file_path: str | os.PathLike[str],
    out: str | os.PathLike[str],
    *,
    color_by: str = "velocity",
    fps: float = 20.0,
    size: tuple[float, float] = (6.4, 4.8),
    dpi: float = 100.0,
    progress: bool = True,
) -> Path:
    """Animate every frame of a run file as a scatter plot; write a GIF or an MP4.

    Fluid particles (``particle_type == 0``) are coloured by ``color_by``
    on one colour scale for the whole movie (the 1st to 99th percentile of
    the fluid values over all frames), with a colour bar; walls are grey.
    The title gives the frame time [s].  The axes are fixed to the extent
    of all particles over all frames, with equal aspect.

    The view is that of :func:`~torchsph.io.plots.plot_frame`: x–y in 2D; in
    3D the plane :func:`~torchsph.io.plots.view_axes` picks (x–z when gravity
    is along z, else x–y), showing at each frame the slice one particle
    spacing thick through the fluid's middle
    (:func:`~torchsph.io.plots.frame_slice`): a projection of every layer
    shows nothing readable.

    Args:
        run_file_path: A run file (positions [T, N, d] in [m]).
        out: Output path ending in ``.gif`` (Pillow) or ``.mp4`` (ffmpeg,
            H.264).  Written atomically: a temporary file beside it is
            moved onto it at the end.
        color_by: ``"velocity"`` (``|u|`` [m/s]; ``"speed"`` is a
            synonym), ``"pressure"`` [Pa] or ``"density"`` [kg/m^3].
        fps: Frames per second of the movie (> 0).
        size: Frame size (width, height) in inches; the movie is
            ``size[0]*dpi`` x ``size[1]*dpi`` pixels (MP4: rounded down to
            even numbers, as H.264 requires).
        dpi: Pixels per inch.
        progress: Show a progress bar over the frames (tqdm, on stderr).

    Returns:
        The path written (``out``).

    Raises:
        ValueError: If ``color_by``, ``fps``, ``size``, ``dpi`` or the suffix
            of ``out`` is not allowed, or the file is not a run file.
        FileNotFoundError: If the run file does not exist.
        RuntimeError: For an MP4 when no ffmpeg can be found.
        ImportError: If matplotlib is not installed.
    """
    if color_by not in _COLOR_FIELDS:
        raise ValueError(f"color_by must be one of {sorted(_COLOR_FIELDS)}, got {color_by!r}")
    if not (np.isfinite(fps) and fps > 0):
        raise ValueError(f"fps must be a finite number > 0, got {fps!r}")
    if len(size) != 2 or not all(np.isfinite(s) and s > 0 for s in size):
        raise ValueError(f"size must be (width, height) in inches, both > 0, got {size!r}")
    if not (np.isfinite(dpi) and dpi > 0):
        raise ValueError(f"dpi must be a finite number > 0, got {dpi!r}")
    out = Path(out)
    suffix = out.suffix.lower()
    if suffix not in _FORMATS:
        raise ValueError(f"out must end in {' or '.join(_FORMATS)}, got {out.name!r}")
    run_path = Path(run_file_path)
    if not run_path.is_file():
        raise FileNotFoundError(f"run file not found: {run_path}")
    ffmpeg = _ffmpeg_exe() if suffix == ".mp4" else None
    size = (float(size[0]), float(size[1]))

    with h5py.File(run_path, "r") as f:
        missing = [name for name in ("time", "particle_type", *_FIELDS) if name not in f]
        if missing:
            raise ValueError(f"{run_path} is not a torchsph run file (missing {', '.join(missing)})")
        times = np.asarray(f["time"][()], dtype=np.float64)
        num_frames = int(times.shape[0])
        if num_frames == 0:
            raise ValueError(f"{run_path} has no frames")
        fluid = np.asarray(f["particle_type"][()]) == 0
        wall = ~fluid
        dim = int(f["position"].shape[2])
        config = json.loads(_attr_str(f.attrs["config"])) if "config" in f.attrs else {}
        ax0, ax1, across = view_axes(dim, config)  # as plot_frame: 3D frames are a slice

        # First pass: fixed axis limits and colour scale over the whole run.
        lo = np.full(dim, np.inf)
        hi = np.full(dim, -np.inf)
        samples = []
        for t in range(num_frames):
            pos = np.asarray(f["position"][t], dtype=np.float64)
            lo, hi = np.minimum(lo, pos.min(axis=0)), np.maximum(hi, pos.max(axis=0))
            if fluid.any():
                samples.append(_field_values(f, color_by, t)[fluid])
        vmin, vmax = (np.percentile(np.concatenate(samples), _COLOR_PERCENTILES) if samples else (0.0, 1.0))
        if not vmax > vmin:  # a uniform field (a fluid at rest): any non-empty range
            vmin, vmax = vmin - 0.5, vmax + 0.5

        # Marker size from the first frame's spacing (in 3D, of its slice).
        pos0 = np.asarray(f["position"][0], dtype=np.float64)
        if across is not None:
            pos0 = pos0[frame_slice(pos0, fluid, across)[0]]
        x0 = pos0[:, ax0]
        y0 = pos0[:, ax1] if dim > 1 else np.zeros_like(x0)
        marker_area = _marker_area(x0, y0, size, min(dim, 2))

        fig = _new_figure(size, dpi)
        ax = fig.add_subplot()
        empty = np.zeros((0, 2))
        walls = ax.scatter(empty[:, 0], empty[:, 1], s=marker_area, c="0.6", marker="s", linewidths=0)
        particles = ax.scatter(empty[:, 0], empty[:, 1], s=marker_area, c=np.zeros(0), cmap="viridis",
                               vmin=vmin, vmax=vmax, linewidths=0)
        fig.colorbar(particles, ax=ax, label=_COLOR_FIELDS[color_by])
        pad = 0.02 * float(np.max(hi - lo)) if np.isfinite(hi - lo).all() else 0.0
        ax.set_xlim(lo[ax0] - pad, hi[ax0] + pad)
        if dim > 1:
            ax.set_ylim(lo[ax1] - pad, hi[ax1] + pad)
        # Fixed limits, so the box (not the limits) takes the equal aspect.
        ax.set_aspect("equal" if dim > 1 else "auto", adjustable="box")
        ax.set_xlabel(f"{_AXIS_NAMES[ax0]} [m]")
        ax.set_ylabel(f"{_AXIS_NAMES[ax1]} [m]" if dim > 1 else "")
        title = ax.set_title("")

        def draw(t: int) -> None:
            pos = np.asarray(f["position"][t], dtype=np.float64)
            xy = np.stack([pos[:, ax0], pos[:, ax1] if dim > 1 else np.zeros(pos.shape[0])], axis=1)
            keep = np.ones(pos.shape[0], dtype=bool)
            label = f"t = {times[t]:.4g} s"
            if across is not None:  # the slice through the fluid's middle at this frame
                keep, centre, half_width = frame_slice(pos, fluid, across)
                label += f", slice |{_AXIS_NAMES[across]} - {centre:.3g}| < {half_width:.3g} m"
            shown_wall = wall & keep
            walls.set_offsets(xy[shown_wall] if shown_wall.any() else empty)
            value = _field_values(f, color_by, t)
            idx = np.flatnonzero(fluid & keep)
            particles.set_offsets(xy[idx] if idx.size else empty)
            particles.set_array(value[idx])
            title.set_text(label)

        tmp = out.with_name(f"{out.stem}.tmp-{os.getpid()}{suffix}")  # the writers pick the format by suffix
        try:
            _write_movie(fig, draw, num_frames, tmp, fps=fps, dpi=dpi, ffmpeg=ffmpeg, progress=progress)
            os.replace(tmp, out)
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise
    logger.info("wrote %s (%d frames, coloured by %s)", out, num_frames, color_by)
    return out


def _write_movie(fig: Any, draw: Any, num_frames: int, path: Path, *, fps: float, dpi: float,
                 ffmpeg: str | None, progress: bool) -> None:
    """Draw frames 0..T-1 with ``draw(t)`` and grab each into a GIF (ffmpeg None) or an MP4."""
    import matplotlib
    from matplotlib.animation import FFMpegWriter, PillowWriter

    # Scoped rcParams: the global ones stay as they were.  With both layout options off,
    # set_layout_engine(None) below really removes the engine.
    rc: dict[str, Any] = {"figure.autolayout": False, "figure.constrained_layout.use": False}
    if ffmpeg is None:
        writer = PillowWriter(fps=fps)
    else:
        writer = FFMpegWriter(fps=fps, codec="h264")
        rc["animation.ffmpeg_path"] = ffmpeg
    with matplotlib.rc_context(rc), writer.saving(fig, str(path), dpi):
        # Lay the figure out once (fixed axes and colour bar: the layout cannot change), then
        # freeze it; constrained layout would otherwise redo every text extent twice per frame.
        draw(0)
        fig.canvas.draw()
        fig.set_layout_engine(None)  # None (not "none"), or savefig still lays out before each frame
        for t in tqdm(range(num_frames), desc=f"render {path.suffix[1:]}", unit="frame", disable=not progress):
            draw(t)
            writer.grab_frame()
