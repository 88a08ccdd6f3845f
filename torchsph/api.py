"""``torchsph.run``: a scene in, frames and a summary out."""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from torchsph.integrate.loop import RunStats, simulate
from torchsph.io.runfile import Frame, RunFileWriter
from torchsph.scene.files import config_to_dict, load_scene_file, with_overrides
from torchsph.scene.scenes import SCENES, Scene, build_scene, default_config
from torchsph.scene.validation import dam_break_front, scene_metrics

__all__ = ["RunResult", "run", "resolve_config"]

logger = logging.getLogger(__name__)


@dataclass
class RunResult:
    """What ``run`` returns.

    Attributes:
        scene: the built scene.
        frames: frames in time order (rows in particle_id order; positions ``[N, d]`` [m]).
        summary: wall time [s], steps, particle-steps per second and the scene's validation metric.
        path: the run file written, if any.
    """

    scene: Scene
    frames: list[Frame]
    summary: dict
    path: Path | None = None


def resolve_config(scene: str | Path | object, **overrides: Any) -> object:
    """A typed config from a built-in name, a TOML file or a config object, with overrides applied."""
    if isinstance(scene, (str, Path)) and str(scene) in SCENES:
        config = default_config(str(scene))
    elif isinstance(scene, (str, Path)):
        path = Path(scene)
        if not path.exists():
            raise ValueError(f"{scene!r} is neither a built-in scene ({', '.join(SCENES)}) nor a scene file")
        config = load_scene_file(path)
    else:
        config = scene
    return with_overrides(config, **overrides)


def run(
    scene: str | Path | object = "dam-break",
    *,
    out: str | Path | None = None,
    t_end: float | None = None,
    frame_interval: float | None = None,
    progress: bool = False,
    max_steps: int | None = None,
    **overrides: Any,
) -> RunResult:
    """Run a built-in scene (``"dam-break"``), a scene file or a config.

    Args:
        scene: name, TOML path or typed config.
        out: write the run file (HDF5) there, atomically, plus a PNG beside it.
        t_end: end time [s] (default: the scene's).
        frame_interval: simulated time between frames [s].
        progress: show a progress bar.
        max_steps: stop early (smoke tests).
        **overrides: scene keys (``resolution=30``) and solver keys (``kernel="cubic_spline"``).

    Example:
        >>> result = torchsph.run("dam-break", resolution=10, t_end=0.01)  # doctest: +SKIP
        >>> result.frames[-1].position.shape  # [N, 2] [m]   # doctest: +SKIP
    """
    config = resolve_config(scene, t_end=t_end, **overrides)
    built = build_scene(config)
    stats = RunStats()
    frames: list[Frame] = []
    writer = None
    if out is not None:
        order = built.state.particle_id.argsort()
        writer = RunFileWriter(out, particle_type=built.state.kind[order], config=config_to_dict(config))
    try:
        for frame in simulate(built, frame_interval=frame_interval, progress=progress,
                              max_steps=max_steps, stats=stats):
            frames.append(frame)
            if writer is not None:
                writer.append(frame)
        summary = {
            "scene": built.name,
            "num_particles": built.state.num_particles,
            "num_fluid": int(built.state.is_fluid.sum()),
            "steps": stats.steps,
            "rebuilds": stats.rebuilds,
            "wall_time_s": stats.wall_time,
            "particle_steps_per_s": stats.particle_steps_per_second,
            "min_dt_s": stats.min_dt,
            "max_dt_s": stats.max_dt,
            "simulated_time_s": frames[-1].time,
            "metrics": scene_metrics(built, frames),
        }
        if writer is not None:
            writer.set_summary(summary)
            writer.close()
    except BaseException:
        if writer is not None:
            writer.abort()
        raise
    path = Path(out) if out is not None else None
    if path is not None:
        _save_pictures(built, frames, path)
    return RunResult(built, frames, summary, path)


def _save_pictures(scene: Scene, frames: list[Frame], path: Path) -> None:
    try:
        from torchsph.io.plots import plot_frame, plot_front
        from torchsph.io.runfile import read_run_file
    except ImportError:  # matplotlib missing: the run file is what matters
        logger.warning("matplotlib not installed; no PNG written (pip install torchsph[viz])")
        return
    plot_frame(read_run_file(path), path.with_suffix(".png"), color_by="pressure")
    if scene.name == "dam-break":
        from torchsph.scene.metrics import martin_moyce_front
        times, front = dam_break_front(scene, frames)
        plot_front(times, front, martin_moyce_front(), path.with_name(path.stem + "_front.png"))
