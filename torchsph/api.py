"""``torchsph.run``: a scene in, frames and a summary out."""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import torch

from torchsph.cases import CASES, build_scene, case_named, default_config, load_scene_file
from torchsph.cases.custom import OutputSettings
from torchsph.integrate.loop import LoopCheckpoint, RunStats, SimulationError, simulate
from torchsph.io.atomic import remove_dead_temporaries
from torchsph.io.runfile import Frame, RunFileWriter, partial_path
from torchsph.io.xdmf import write_xdmf
from torchsph.scene.files import config_from_dict, config_to_dict, with_overrides
from torchsph.scene.scene import Scene

__all__ = ["RunResult", "run", "resolve_config", "checkpoint_path", "build_scene", "scene_metrics",
           "plot_validation", "validation_scenes"]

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
    if isinstance(scene, (str, Path)) and str(scene) in CASES:
        config = default_config(str(scene))
    elif isinstance(scene, (str, Path)):
        path = Path(scene)
        if not path.exists():
            raise ValueError(f"{scene!r} is neither a built-in scene ({', '.join(CASES)}) nor a scene file")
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
    resume: bool = False,
    **overrides: Any,
) -> RunResult:
    """Run a built-in scene (``"dam-break"``), a scene file or a config.

    With ``out``, frames stream into ``<out>.partial`` and, after each frame, a checkpoint of the
    loop goes to ``<out>.resume.pt`` (``checkpoint_path``); a clean finish moves the partial file
    onto ``out`` and deletes the checkpoint. An interrupted run (Ctrl-C, a kill, a lost machine)
    leaves both; ``resume=True`` continues it from its last complete frame, with frames and steps
    bitwise identical to an uninterrupted run (on CPU with the same thread count; on a GPU only as
    deterministic as the scatter-adds of the run itself). A blow-up
    (``SimulationError``) deletes both: resuming would fail at the same step.

    Args:
        scene: name, TOML path or typed config.
        out: write the run file (HDF5) there, atomically, plus beside it ``<out stem>.xdmf`` (ParaView
            opens that; ``torchsph.io.xdmf``) and a PNG.
        t_end: end time [s] (default: the scene's).
        frame_interval: simulated time between frames [s] (default: ``t_end / frames`` of a scene
            file's ``[output]`` table, else the loop's default). The file's ``[output] path`` is
            used by ``torchsph run`` only; here nothing is written without ``out``.
        progress: show a progress bar.
        max_steps: stop after this many steps in all (smoke tests).
        resume: continue the interrupted run at ``out`` (needs ``out``). The config, ``t_end`` and
            ``frame_interval`` must be the interrupted run's (else ``ValueError`` naming what differs,
            and the partial file is kept). Without a partial file and checkpoint it starts from t = 0.
            The summary's ``wall_time_s`` adds up all sessions; frames before the resume point come
            back from the run file, at its storage precision (float32), so metrics over all frames may
            differ from an uninterrupted run's in the last float32 digits.
        **overrides: scene keys (``resolution=30``) and solver keys (``kernel="cubic_spline"``).

    Without ``resume``, an earlier partial file and checkpoint at ``out`` are replaced.

    Example:
        >>> result = torchsph.run("dam-break", resolution=10, t_end=0.01)  # doctest: +SKIP
        >>> result.frames[-1].position.shape  # [N, 2] [m]   # doctest: +SKIP
    """
    config = resolve_config(scene, t_end=t_end, **overrides)
    built = build_scene(config)
    output = getattr(config, "output", None)
    if frame_interval is None and isinstance(output, OutputSettings):
        frame_interval = built.t_end / output.frames
    if resume and out is None:
        raise ValueError("resume=True needs out=, the run file of the interrupted run")
    stats = RunStats()
    frames: list[Frame] = []
    writer = None
    checkpoint: LoopCheckpoint | None = None
    save_checkpoint: Callable[[LoopCheckpoint], None] | None = None
    if out is not None:
        Path(out).parent.mkdir(parents=True, exist_ok=True)
        remove_dead_temporaries(checkpoint_path(out))  # of a run killed while checkpointing
        kinds = built.state.kind[built.state.particle_id.argsort()]
        config_dict = config_to_dict(config)
        if resume:
            writer, checkpoint, frames = _reopen(Path(out), built, kinds, config_dict)
        if writer is None:
            # A stale checkpoint must never be paired with the new partial file.
            checkpoint_path(out).unlink(missing_ok=True)
            writer = RunFileWriter(out, particle_type=kinds, config=config_dict)
        save_checkpoint = _checkpoint_saver(writer, checkpoint_path(out))
    try:
        for frame in simulate(built, frame_interval=frame_interval, progress=progress, max_steps=max_steps,
                              stats=stats, resume_from=checkpoint, on_checkpoint=save_checkpoint):
            frames.append(frame)
            if writer is not None:
                writer.append(frame)
        summary = {
            "scene": built.name,
            "num_particles": built.state.num_particles,
            "num_fluid": int(built.state.is_fluid.sum()),
            "steps": stats.steps,
            "rebuilds": stats.rebuilds,
            "spilled": stats.spilled,
            "wall_time_s": stats.wall_time,
            "particle_steps_per_s": stats.particle_steps_per_second,
            "min_dt_s": stats.min_dt,
            "max_dt_s": stats.max_dt,
            "simulated_time_s": frames[-1].time,
            "resumed_from_step": None if checkpoint is None else checkpoint.step,
            "metrics": scene_metrics(built, frames),
        }
        if writer is not None:
            writer.set_summary(summary)
            writer.close()
            checkpoint_path(out).unlink(missing_ok=True)
    except SimulationError:
        if writer is not None:  # a resume would blow up at the same step: keep nothing
            writer.abort()
            checkpoint_path(out).unlink(missing_ok=True)
        raise
    except BaseException:
        if writer is not None:
            if checkpoint_path(out).exists():
                writer.suspend()
                logger.warning("run interrupted: kept %s and %s; run again with resume=True (torchsph run ... "
                               "--resume) to continue from the last checkpointed frame", partial_path(out),
                               checkpoint_path(out))
            else:
                writer.abort()
        raise
    path = Path(out) if out is not None else None
    if path is not None:
        try:  # <out>.xdmf: the run file opens in ParaView (its name is final only now)
            write_xdmf(path)
        except ValueError as exc:  # e.g. a ':' in the file name; the run file is what matters
            logger.warning("no XDMF index written: %s", exc)
        _save_pictures(built, frames, path)
    return RunResult(built, frames, summary, path)


def _checkpoint_saver(writer: RunFileWriter, path: Path) -> Callable[[LoopCheckpoint], None]:
    def save(loop_checkpoint: LoopCheckpoint) -> None:
        # The frame reaches the disk before the checkpoint that counts it: a crash in between
        # leaves one frame more in the partial file than the checkpoint, which a resume drops.
        writer.sync()
        loop_checkpoint.save(path)

    return save


def checkpoint_path(out: str | Path) -> Path:
    """The loop checkpoint kept beside the run file ``out`` while it is written: ``<out>.resume.pt``."""
    out = Path(out)
    return out.with_name(f"{out.name}.resume.pt")


def _reopen(out: Path, scene: Scene, kinds: torch.Tensor,
            config: dict) -> tuple[RunFileWriter | None, LoopCheckpoint | None, list[Frame]]:
    """The writer, checkpoint and frames so far of the interrupted run at ``out``; ``None``s if there is none.

    Raises:
        ValueError: the partial file holds another config (naming the keys), is damaged, or does not
            match its checkpoint; the partial file and checkpoint are then left as they are.
    """
    partial, saved = partial_path(out), checkpoint_path(out)
    if not (partial.exists() and saved.exists()):
        missing = " and ".join(str(p) for p in (partial, saved) if not p.exists())
        logger.info("nothing to resume (no %s): starting %s from t = 0", missing, out)
        return None, None, []
    checkpoint = LoopCheckpoint.load(saved, device=scene.state.position.device)
    writer = RunFileWriter.reopen(out, particle_type=kinds, config=config, num_frames=checkpoint.frames)
    try:
        try:
            stored = writer.read_frames()
        except OSError as exc:
            raise ValueError(f"the partial run file {partial} is damaged ({exc}); rerun without resuming") from exc
        _check_matches_checkpoint(stored[-1], checkpoint, partial, saved)
    except BaseException:
        writer.suspend()
        raise
    like = scene.state.position  # the dtype and device of the frames simulate yields
    frames = [dataclasses.replace(f, position=f.position.to(like), velocity=f.velocity.to(like),
                                  pressure=f.pressure.to(like), density=f.density.to(like)) for f in stored]
    logger.info("resuming %s at t = %.6g s (step %d, frame %d)", out, checkpoint.state.time, checkpoint.step,
                checkpoint.frames)
    return writer, checkpoint, frames


def _check_matches_checkpoint(stored: Frame, checkpoint: LoopCheckpoint, partial: Path, saved: Path) -> None:
    """Raise ``ValueError`` unless the partial file's last kept frame is the checkpoint's state.

    Appending a frame can rewrite the chunk that holds the previous ones; this catches a file a crash
    left half-updated, which would otherwise continue silently with wrong early frames.
    """
    state = checkpoint.state.in_id_order()
    same = stored.time == state.time and stored.step == checkpoint.step and all(
        torch.equal(getattr(stored, name), getattr(state, name).cpu().to(getattr(stored, name).dtype))
        for name in ("position", "velocity", "pressure", "density"))
    if not same:
        raise ValueError(f"frame {checkpoint.frames - 1} of the partial run file {partial} does not match the "
                         f"checkpoint {saved} (t = {checkpoint.state.time:.6g} s, "
                         f"step {checkpoint.step}): the files are damaged or from different runs; rerun without "
                         f"resuming")


def scene_metrics(scene: Scene, frames: list[Frame]) -> dict:
    """The scene's validation figures (its case's ``metrics``; empty for a case without a reference)."""
    case = case_named(scene.name)
    return case.metrics(scene, frames) if case.metrics is not None else {}


def _save_pictures(scene: Scene, frames: list[Frame], path: Path) -> None:
    try:
        from torchsph.io.plots import plot_frame
        from torchsph.io.runfile import read_run_file
    except ImportError:  # matplotlib missing: the run file is what matters
        logger.warning("matplotlib not installed; no PNG written (pip install torchsph[viz])")
        return
    plot_frame(read_run_file(path), path.with_suffix(".png"), color_by="pressure")
    pictures = case_named(scene.name).pictures
    if pictures is not None:
        pictures(scene, frames, path)


def validation_scenes() -> tuple[str, ...]:
    """Scenes whose run files :func:`plot_validation` can compare with a reference."""
    return tuple(name for name, case in CASES.items() if case.plot is not None)


def plot_validation(run_file_path: str | Path, out: str | Path, *, size: tuple[float, float] = (6, 4),
                    dpi: float = 120) -> Path:
    """The scene's validation curve against its reference, from a run file, as a PNG.

    The scene is rebuilt from the config stored in the run file (its ``config`` attribute) and its
    case's ``plot`` draws the same figures as its ``metrics``: the dam break's surge front against
    Martin & Moyce (1952), Poiseuille's velocity profiles against the series solution (Morris et
    al. 1997), Taylor–Green's kinetic-energy decay against ``exp(2 b t)``, the hydrostatic pressure
    against ``rho g (H - y)``, the cavity's centrelines against Ghia et al. (1982) at Re = 100.

    Args:
        run_file_path: A run file of one of :func:`validation_scenes`.
        out: Output PNG path.
        size: Figure size (width, height) in inches.
        dpi: Resolution; the PNG is ``size[0]*dpi`` x ``size[1]*dpi`` pixels.

    Returns:
        The path written.

    Raises:
        FileNotFoundError: If the run file does not exist.
        ValueError: If its scene has no reference curve (the message lists the scenes that have one),
            or the rebuilt scene does not have the run file's particles.
        ImportError: If matplotlib is not installed.
    """
    from torchsph.io.runfile import read_run_file

    run = read_run_file(run_file_path)
    name = run.config.get("scene")
    case = CASES.get(name)
    if case is None or case.plot is None:
        raise ValueError(f"scene {name!r} of {run_file_path} has no reference curve to plot against; "
                         f"validation plots exist for {', '.join(validation_scenes())}")
    scene = case.build(config_from_dict(run.config, {name: case.config}))
    if scene.state.num_particles != run.num_particles:
        raise ValueError(f"{run_file_path}: its config builds {scene.state.num_particles} particles, the file holds "
                         f"{run.num_particles}; it was written by another version of the {name} scene")
    try:
        return case.plot(scene, run, Path(out), size=size, dpi=dpi)
    except ValueError as exc:
        raise ValueError(f"{run_file_path}: {exc}") from None
