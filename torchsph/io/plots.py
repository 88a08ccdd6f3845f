"""PNG plots of run files and curves (matplotlib, Agg canvas); a case's validation plot uses them.

matplotlib is an optional dependency (the ``viz`` extra) and is imported
lazily inside the functions, so :mod:`torchsph.io` imports without it.  The
figures are drawn on :class:`matplotlib.backends.backend_agg.FigureCanvasAgg`
directly, without :mod:`matplotlib.pyplot`, so the process-wide backend and
pyplot's figure registry are left untouched.  Every PNG is exactly
``size[0] * dpi`` by ``size[1] * dpi`` pixels.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from torchsph.io.runfile import RunFile

__all__ = ["plot_frame", "plot_front", "plot_curves", "frame_view", "frame_slice", "view_axes"]

logger = logging.getLogger(__name__)

#: ``color_by`` choices of :func:`plot_frame`: label of the colour bar.
_COLOR_FIELDS: dict[str, str] = {
    "pressure": "pressure $p$ [Pa]",
    "velocity": r"speed $|\mathbf{u}|$ [m/s]",
    "speed": r"speed $|\mathbf{u}|$ [m/s]",
    "density": r"density $\rho$ [kg/m$^3$]",
}
_AXIS_NAMES = ("x", "y", "z")


def _new_figure(size: tuple[float, float], dpi: float) -> Any:
    """Return a matplotlib Figure on an Agg canvas, raising a helpful ImportError."""
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError as exc:  # pragma: no cover - exercised via monkeypatch in tests
        raise ImportError(
            "torchsph plotting needs matplotlib; install the `viz` extra: pip install 'torchsph[viz]'"
        ) from exc
    fig = Figure(figsize=size, dpi=dpi, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _save(fig: Any, path: str | os.PathLike[str], dpi: float) -> Path:
    out = Path(path)
    fig.savefig(out, dpi=dpi, format="png")
    logger.info("wrote plot %s", out)
    return out


def plot_frame(
    run: RunFile,
    path: str | os.PathLike[str],
    *,
    frame: int = -1,
    color_by: str = "pressure",
    size: tuple[float, float] = (6, 4),
    dpi: float = 120,
) -> Path:
    """Scatter plot of one frame of a run, written as a PNG.

    Fluid particles (``particle_type == 0``) are coloured by ``color_by``
    with a colour bar; walls (``particle_type != 0``) are grey.  The view is
    x–y (in 1D the particles lie on a line), with equal aspect.  In 3D it
    is a slice one particle spacing thick through the fluid's middle
    (:func:`frame_slice`), across the axis :func:`frame_view` picks: z (an
    x–y picture) unless gravity points along z, then y (the side view x–z).
    A projection of every layer would draw the layers' different values
    over one another.

    Args:
        run: The run file, positions [T, N, d] in [m].
        path: Output PNG path.
        frame: Frame index (negative counts from the end).
        color_by: ``"pressure"`` [Pa], ``"velocity"`` (or ``"speed"``) for
            ``|u|`` [m/s], or ``"density"`` [kg/m^3].
        size: Figure size (width, height) in inches.
        dpi: Resolution; the PNG is ``size[0]*dpi`` x ``size[1]*dpi`` pixels.

    Returns:
        The path written.

    Raises:
        ValueError: If ``color_by`` is unknown.
        IndexError: If ``frame`` is out of range.
        ImportError: If matplotlib is not installed.
    """
    if color_by not in _COLOR_FIELDS:
        raise ValueError(f"color_by must be one of {sorted(_COLOR_FIELDS)}, got {color_by!r}")
    t = run.time.shape[0]
    if not -t <= frame < t:
        raise IndexError(f"frame {frame} out of range for a run with {t} frames")

    pos = np.asarray(run.position[frame], dtype=np.float64)  # [N, d]
    dim = pos.shape[1]
    ax0, ax1, across = frame_view(run)
    if color_by == "pressure":
        value = np.asarray(run.pressure[frame], dtype=np.float64)
    elif color_by == "density":
        value = np.asarray(run.density[frame], dtype=np.float64)
    else:
        value = np.linalg.norm(np.asarray(run.velocity[frame], dtype=np.float64), axis=1)

    fluid = np.asarray(run.particle_type) == 0
    title = f"t = {float(run.time[frame]):.4g} s"
    if across is not None:
        keep, centre, half_width = frame_slice(pos, fluid, across)
        pos, value, fluid = pos[keep], value[keep], fluid[keep]
        title += f", slice |{_AXIS_NAMES[across]} - {centre:.3g}| < {half_width:.3g} m"
    wall = ~fluid
    x = pos[:, ax0]
    y = pos[:, ax1] if dim > 1 else np.zeros_like(x)

    fig = _new_figure(size, dpi)
    ax = fig.add_subplot()
    marker_area = _marker_area(x, y, size, dim)
    if wall.any():
        ax.scatter(x[wall], y[wall], s=marker_area, c="0.6", marker="s", linewidths=0, label="wall")
    if fluid.any():
        sc = ax.scatter(x[fluid], y[fluid], s=marker_area, c=value[fluid], cmap="viridis", linewidths=0)
        fig.colorbar(sc, ax=ax, label=_COLOR_FIELDS[color_by])
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel(f"{_AXIS_NAMES[ax0]} [m]")
    ax.set_ylabel(f"{_AXIS_NAMES[ax1]} [m]" if dim > 1 else "")
    ax.set_title(title)
    return _save(fig, path, dpi)


def frame_view(run: RunFile) -> tuple[int, int, int | None]:
    """``(horizontal axis, vertical axis, axis sliced across or None)`` of :func:`plot_frame`: :func:`view_axes`
    of the run's dimension and config."""
    return view_axes(run.dim, run.config)


def view_axes(dim: int, config: object) -> tuple[int, int, int | None]:
    """``(horizontal axis, vertical axis, axis sliced across or None)`` of a ``dim``-D run with ``config``.

    1D: ``(0, 0, None)``; 2D: ``(0, 1, None)``; 3D: ``(0, 2, 1)``, the side view x–z, when the run's
    config has a ``gravity`` vector along z (z is up in the 3D free-surface scenes), else ``(0, 1, 2)``:
    the periodic 3D scenes (Taylor–Green, the extruded cavity, reverse Poiseuille) flow in x–y.
    """
    if dim < 3:
        return 0, dim - 1, None
    gravity = config.get("gravity") if isinstance(config, dict) else None
    if isinstance(gravity, (list, tuple)) and len(gravity) == 3:
        g = np.abs(np.asarray(gravity, dtype=np.float64))
        if g[2] > 0 and g[2] >= g.max():
            return 0, 2, 1
    return 0, 1, 2


def frame_slice(position: np.ndarray, fluid: np.ndarray, axis: int) -> tuple[np.ndarray, float, float]:
    """The particles of a slice one particle spacing thick across ``axis``, through the fluid's middle.

    The spacing is estimated as ``(V / F) ** (1/k)``, ``V`` the volume of the fluid's bounding box
    over the ``k`` axes it extends along and ``F`` its particle count (a lattice block's spacing to
    within a factor ``(n - 1) / n``; larger once the fluid has spread, which only thickens the slice).  The slice is centred on the fluid particle nearest the middle of the fluid's
    extent along ``axis``, so on a lattice it holds that particle's whole layer and no other.

    Args:
        position: Positions [N, 3] [m].
        fluid: Fluid mask [N].
        axis: The axis the slice is across (:func:`frame_view`).

    Returns:
        ``(mask [N], centre [m], half width [m])``: ``mask`` is ``|position[:, axis] - centre| <
        half width``.
    """
    points = position[fluid] if fluid.any() else position
    if points.shape[0] == 0:
        return np.zeros(0, dtype=bool), 0.0, 0.0
    extent = np.ptp(points, axis=0)
    volume = float(np.prod(extent[extent > 0])) if (extent > 0).any() else 0.0
    dims = int((extent > 0).sum())
    spacing = (volume / points.shape[0]) ** (1.0 / dims) if dims else 0.0
    coordinate = points[:, axis]
    middle = 0.5 * (coordinate.min() + coordinate.max())
    centre = float(coordinate[np.argmin(np.abs(coordinate - middle))])
    # A degenerate extent (one layer): keep the layer, whatever the spacing says.
    half_width = 0.5 * spacing if spacing > 0 else np.inf
    return np.abs(position[:, axis] - centre) < half_width, centre, float(half_width)


def _marker_area(x: np.ndarray, y: np.ndarray, size: tuple[float, float], dim: int) -> float:
    """Marker area [pt^2] so neighbouring particles roughly touch."""
    n = max(1, x.shape[0])
    width = float(np.ptp(x)) if x.size else 0.0
    height = float(np.ptp(y)) if y.size else 0.0
    if width <= 0.0 and height <= 0.0:
        return 20.0
    if dim == 1 or height <= 0.0 or width <= 0.0:
        spacing = max(width, height) / n
    else:
        spacing = np.sqrt(width * height / n)
    # The axes take roughly 70 % of the figure; equal aspect -> limiting extent decides.
    axes_pts = 0.7 * 72.0 * min(size[0] / max(width, 1e-300), size[1] / max(height, 1e-300))
    diameter = spacing * axes_pts
    return float(np.clip(diameter**2, 0.05, 40.0))


def plot_front(
    times_nd: np.ndarray,
    front_nd: np.ndarray,
    reference: np.ndarray,
    path: str | os.PathLike[str],
    *,
    label: str = "torchsph",
    size: tuple[float, float] = (6, 4),
    dpi: float = 120,
) -> Path:
    """Dam-break surge front ``Z`` against ``T`` with the experiment as markers.

    Args:
        times_nd: Dimensionless times ``T = t sqrt(2g/a)`` [K].
        front_nd: Dimensionless front positions ``Z = z/a`` [K].
        reference: Experimental points [K', 2] as columns (T, Z), drawn as
            markers labelled "Martin & Moyce (1952)".
        path: Output PNG path.
        label: Legend label of the simulated curve.
        size: Figure size (width, height) in inches.
        dpi: Resolution.

    Returns:
        The path written.

    Raises:
        ValueError: If the array shapes do not match.
        ImportError: If matplotlib is not installed.
    """
    times = np.asarray(times_nd, dtype=np.float64).reshape(-1)
    front = np.asarray(front_nd, dtype=np.float64).reshape(-1)
    if times.shape != front.shape:
        raise ValueError(f"times_nd and front_nd must have the same length, got {times.shape} and {front.shape}")
    ref = np.asarray(reference, dtype=np.float64)
    if ref.ndim != 2 or ref.shape[1] != 2:
        raise ValueError(f"reference must have shape [K, 2] (T, Z), got {ref.shape}")

    fig = _new_figure(size, dpi)
    ax = fig.add_subplot()
    ax.plot(times, front, "-", color="C0", label=label)
    ax.plot(ref[:, 0], ref[:, 1], "o", color="k", markerfacecolor="none", label="Martin & Moyce (1952)")
    ax.set_xlabel(r"$T = t\,\sqrt{2g/a}$")
    ax.set_ylabel(r"$Z = z/a$")
    ax.grid(True, alpha=0.3)
    ax.legend()
    return _save(fig, path, dpi)


def plot_curves(
    curves: Sequence[tuple[str, Any, Any, Any]],
    path: str | os.PathLike[str],
    *,
    xlabel: str,
    ylabel: str,
    title: str,
    logy: bool = False,
    legend: str = "best",
    legend_columns: int = 1,
    size: tuple[float, float] = (6, 4),
    dpi: float = 120,
) -> Path:
    """Generic line plot of several labelled curves.

    Args:
        curves: ``(label, x, y, style)`` tuples; ``x`` and ``y`` are 1-D
            sequences of equal length; ``style`` is a matplotlib format
            string (``"k--"``, ``"o"``), a dict of ``Axes.plot`` keyword
            arguments, or ``None`` for the default.
        path: Output PNG path.
        xlabel: x-axis label (include the unit).
        ylabel: y-axis label (include the unit).
        title: Figure title.
        logy: Logarithmic y axis.
        legend: ``"best"``: inside the axes where matplotlib finds the least
            overlap; ``"below"``: under the axes, clear of the data (for
            curves that fill the axes).
        legend_columns: Columns of the legend.
        size: Figure size (width, height) in inches.
        dpi: Resolution.

    Returns:
        The path written.

    Raises:
        ValueError: If a curve's x and y lengths differ, a style is invalid
            or ``legend`` is not one of the above.
        ImportError: If matplotlib is not installed.
    """
    if legend not in ("best", "below"):
        raise ValueError(f"legend must be 'best' or 'below', got {legend!r}")
    fig = _new_figure(size, dpi)
    ax = fig.add_subplot()
    for label, x, y, style in curves:
        xs = np.asarray(x, dtype=np.float64).reshape(-1)
        ys = np.asarray(y, dtype=np.float64).reshape(-1)
        if xs.shape != ys.shape:
            raise ValueError(f"curve {label!r}: x and y lengths differ ({xs.size} vs {ys.size})")
        if style is None:
            ax.plot(xs, ys, label=label)
        elif isinstance(style, str):
            ax.plot(xs, ys, style, label=label)
        elif isinstance(style, dict):
            ax.plot(xs, ys, label=label, **style)
        else:
            raise ValueError(f"curve {label!r}: style must be a format string, a dict or None, got {style!r}")
    if logy:
        ax.set_yscale("log")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(True, alpha=0.3, which="both" if logy else "major")
    if curves and legend == "below":
        # A figure legend placed "outside": constrained layout shrinks the axes to make room.
        fig.legend(*ax.get_legend_handles_labels(), loc="outside lower center", ncols=legend_columns,
                   fontsize="small")
    elif curves:
        ax.legend(ncols=legend_columns)
    return _save(fig, path, dpi)
