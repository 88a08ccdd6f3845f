"""``torchsph.run``: a scene in, frames and a summary out."""

from __future__ import annotations

import difflib
import errno
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import torch

from torchsph.cases import CASES, build_scene, case_named, default_config, load_scene_file
from torchsph.cases.custom import OutputSettings
from torchsph.checks import finite_float, integer, require
from torchsph.datasets import generate as _generate
from torchsph.datasets.generate import DatasetRecipe, GenerationReport
from torchsph.datasets.lagrangebench import restate_metadata
from torchsph.integrate.loop import simulate
from torchsph.integrate.memory import check_run_memory
from torchsph.io.lock import output_lock
from torchsph.io.resume import check_replaceable, checkpoint_path, open_run_file
from torchsph.io.runfile import RunFileFrames, partial_path
from torchsph.io.xdmf import write_xdmf
from torchsph.scene.files import config_from_dict, config_to_dict, with_overrides
from torchsph.scene.scene import Scene
from torchsph.trajectory import Frame, RunStats, SimulationError
from torchsph.trajectory.interrupt import interruptible, stop_if_interrupted

__all__ = ["RunResult", "run", "check_device", "check_dtype", "resolve_config", "scene_file", "recipe_file",
           "checkpoint_path", "build_scene", "scene_metrics", "plot_validation", "validation_scenes",
           "recipe_from_dict", "load_recipe", "generate_dataset", "restate_metadata"]

logger = logging.getLogger(__name__)


@dataclass
class RunResult:
    """What ``run`` returns.

    Attributes:
        scene: the built scene.
        frames: frames in time order (rows in particle_id order; positions ``[N, d]`` [m]): a list, or
            with ``run(out=...)`` by default a ``RunFileFrames`` that reads the run file on access.
        summary: wall time [s], steps, particle-steps per second and the scene's validation metric.
        path: the run file written, if any.
        picture: the PNG of its last frame beside it; ``None`` without a run file or without matplotlib.
    """

    scene: Scene
    frames: Sequence[Frame]
    summary: dict
    path: Path | None = None
    picture: Path | None = None


def check_device(device: torch.device | str | None) -> torch.device | None:
    """``device`` as a ``torch.device`` that can hold tensors here (``None`` stays ``None``: CPU).

    Raises:
        ValueError: an unknown device name, ``"meta"``, or one this machine or this build of torch
            lacks (e.g. ``"cuda"`` without a GPU), the message naming it.
    """
    if device is None:
        return None
    try:
        resolved = torch.device(device)
    except (RuntimeError, TypeError) as exc:
        raise ValueError(f"unknown device {device!r}: {str(exc).splitlines()[0]}") from None
    if resolved.type == "meta":
        raise ValueError(f"device {device!r} holds shapes, not values: nothing can be simulated on it")
    try:  # the one check that covers every backend: can a tensor be put there?
        torch.empty(0, device=resolved)
    except (RuntimeError, AssertionError) as exc:
        raise ValueError(f"device {device!r} is not available here: {str(exc).splitlines()[0]}") from None
    return resolved


_DTYPES = {"float32": torch.float32, "float64": torch.float64}


def check_dtype(dtype: torch.dtype | str | None) -> torch.dtype | None:
    """``dtype`` (``torch.float32``, ``"float64"``, ...) as a float ``torch.dtype`` (``None`` stays ``None``).

    Raises:
        ValueError: neither float32 nor float64 (the solver's tolerances assume one of them).
    """
    if dtype is None:
        return None
    resolved = _DTYPES.get(dtype) if isinstance(dtype, str) else dtype
    if resolved not in _DTYPES.values():
        raise ValueError(f"dtype {dtype!r} is not one of {', '.join(_DTYPES)}")
    return resolved


#: the least wall time [s] between two committed run checkpoints (``run(checkpoint_interval=...)``): a
#: checkpoint every frame would cost a short run a tenth of its time, and a Ctrl-C commits the last one anyway
CHECKPOINT_INTERVAL = 2.0

RECIPE_FILE_NAME = "recipe.toml"  # a dataset directory's recipe (datasets/<name>/recipe.toml)


def _toml_files(directory: Path) -> list[Path]:
    return sorted(p for p in directory.glob("*.toml") if p.is_file())


def scene_file(path: str | Path) -> Path:
    """The scene file ``path`` names: the file itself, or the one ``*.toml`` scene file in a directory.

    Raises:
        ValueError: a directory with no scene file, several, or only a dataset recipe (``recipe.toml``),
            the message saying what was expected.
    """
    path = Path(path)
    if not path.is_dir():
        return path
    found = [p for p in _toml_files(path) if p.name != RECIPE_FILE_NAME]
    if len(found) == 1:
        return found[0]
    if not found and (path / RECIPE_FILE_NAME).is_file():
        raise ValueError(f"{path} holds a dataset recipe ({RECIPE_FILE_NAME}), not a scene file; "
                         f"generate it with: torchsph dataset {path} --out DIR")
    held = ", ".join(p.name for p in found) if found else "none"
    raise ValueError(f"{path} is a directory: expected a scene file (.toml) or a directory holding exactly one; "
                     f"it holds {held}")


def recipe_file(path: str | Path) -> Path:
    """The dataset recipe ``path`` names: the file itself, else ``recipe.toml`` or the one ``*.toml`` file in
    a directory.

    Raises:
        FileNotFoundError: no such file or directory.
        ValueError: a directory with neither ``recipe.toml`` nor exactly one ``*.toml`` file.
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(errno.ENOENT, "no such recipe file", str(path))
    if not path.is_dir():
        return path
    if (path / RECIPE_FILE_NAME).is_file():
        return path / RECIPE_FILE_NAME
    found = _toml_files(path)
    if len(found) == 1:
        return found[0]
    held = ", ".join(p.name for p in found) if found else "none"
    raise ValueError(f"{path} is a directory: expected a recipe file (.toml) or a directory holding "
                     f"{RECIPE_FILE_NAME} or exactly one .toml file; it holds {held}")


def _unknown_scene(scene: str) -> ValueError:
    close = difflib.get_close_matches(scene, list(CASES), n=1)
    hint = f"did you mean {close[0]!r}? " if close else ""
    return ValueError(f"{scene!r} is neither a built-in scene nor a scene file; {hint}"
                      f"built-in scenes: {', '.join(CASES)}")


def resolve_config(scene: str | Path | object, **overrides: Any) -> object:
    """A typed config from a built-in name, a TOML file (or a directory holding one, :func:`scene_file`) or a
    config object, with overrides applied."""
    if isinstance(scene, (str, Path)) and str(scene) in CASES:
        config = default_config(str(scene))
    elif isinstance(scene, (str, Path)):
        path = Path(scene)
        if not path.exists():
            raise _unknown_scene(str(scene))
        config = load_scene_file(scene_file(path))
    else:
        config = scene
    return with_overrides(config, **overrides)


def run(
    scene: str | Path | object = "dam-break",
    *,
    out: str | Path | None = None,
    t_end: float | None = None,
    frame_interval: float | None = None,
    frame_count: int | None = None,
    progress: bool = False,
    max_steps: int | None = None,
    resume: bool = False,
    keep_frames: bool | None = None,
    device: torch.device | str | None = None,
    dtype: torch.dtype | str | None = None,
    overwrite: bool = False,
    checkpoint_interval: float = CHECKPOINT_INTERVAL,
    **overrides: Any,
) -> RunResult:
    """Run a built-in scene (``"dam-break"``), a scene file or a config.

    With ``out``, frames stream into ``<out>.partial`` (one frame in memory at a time) and, after a
    frame, a checkpoint of the loop goes to ``<out>.resume.pt`` (``checkpoint_path``): after the first
    frame, then at most every ``checkpoint_interval`` seconds of wall time, and at an interruption
    (Ctrl-C, a failed write) the last frame's; a clean finish
    moves the partial file onto ``out`` and deletes the checkpoint. An interrupted run (Ctrl-C, a
    kill, a lost machine) leaves both; ``resume=True`` continues it from its last complete frame,
    with frames and steps bitwise identical to an uninterrupted run (on CPU with the same thread
    count; on a GPU only as deterministic as the scatter-adds of the run itself). A blow-up
    (``SimulationError``) deletes both: resuming would fail at the same step. The summary's metrics
    and the pictures are computed from the run file, read back one frame at a time.

    Args:
        scene: name, TOML path or typed config.
        out: write the run file (HDF5) there, atomically, plus beside it ``<out stem>.xdmf`` (ParaView
            opens that; ``torchsph.io.xdmf``) and a PNG.
        t_end: end time [s] (default: the scene's).
        frame_interval: simulated time between frames [s] (default: ``t_end / frames`` of a scene
            file's ``[output]`` table, else the loop's default). The file's ``[output] path`` is
            used by ``torchsph run`` only; here nothing is written without ``out``.
        frame_count: instead of ``frame_interval``, the number of intervals between frames over the
            run (``frame_interval = t_end / frame_count``; ``frame_count + 1`` frames, t = 0 included,
            each the state at the first step at or after its time; fewer where a step spans an interval).
        progress: show a progress bar.
        max_steps: stop after this many steps in all (smoke tests).
        resume: continue the interrupted run at ``out`` (needs ``out``). The config, ``t_end`` and
            ``frame_interval`` must be the interrupted run's (else ``ValueError`` naming what differs,
            and the partial file is kept). Without a partial file and checkpoint it starts from t = 0.
            The summary's ``wall_time_s`` adds up all sessions.
        keep_frames: keep every frame in memory as ``RunResult.frames`` (a list). Default: without
            ``out``, yes; with ``out``, no: ``RunResult.frames`` then reads the run file one frame at a
            time on access, at its storage precision (float32) converted to the scene's dtype. With
            ``out`` and ``keep_frames=True``, frames before a resume point come back from the file.
        device: where the scene is built and stepped (``"cuda:0"``; default CPU). Frames come back
            on it; the run file, metrics and pictures are written from CPU copies.
        dtype: float dtype of the scene (``torch.float32`` or ``"float32"``): sets the config's
            ``solver.dtype`` (so the run file's config records it).
        overwrite: replace a file at ``out`` that another run wrote. Without it, a run file at ``out``
            written from another config, another ``frame_interval``/``frame_count`` or ``max_steps``
            (the summary's ``request``), a file there that is not a run file, or a PNG beside it with
            no run file, is refused before the scene is built; the same run is rerun in place.
        checkpoint_interval: the least wall time [s] between two committed checkpoints (>= 0; 0: after
            every frame). A checkpoint costs a few milliseconds (the frames made durable, the loop's
            state saved); a kill or a lost machine redoes at most this much computing on a resume.
        **overrides: scene keys (``resolution=30``) and solver keys (``kernel="cubic_spline"``).

    Without ``resume``, an earlier partial file and checkpoint at ``out`` are replaced. One process at a
    time writes ``out``: it holds ``<out>.lock`` (``torchsph.io.lock``) from before the scene is built to
    the end. The summary says whether the run ``resumed`` and from which frame (its last kept one,
    0-based) and step.

    Raises:
        ValueError: ``t_end``, ``frame_interval`` or ``frame_count`` not finite and > 0, ``max_steps`` < 0,
            ``out`` an existing directory (all checked before the scene is built); ``resume`` or
            ``keep_frames=False`` without ``out``; a resume that does not fit; a device that does not
            exist here or a dtype that is not a float dtype; ``OutputExists`` (``torchsph.io.resume``):
            ``out`` holds another run's file; ``OutputLocked`` (``torchsph.io.lock``): another process
            is writing ``out``.

    Example:
        >>> result = torchsph.run("dam-break", resolution=10, t_end=0.01)  # doctest: +SKIP
        >>> result.frames[-1].position.shape  # [N, 2] [m]   # doctest: +SKIP
    """
    if t_end is not None:
        t_end = finite_float("t_end", t_end, positive=True)
    if frame_interval is not None:
        frame_interval = finite_float("frame_interval", frame_interval, positive=True)
    if frame_count is not None:
        frame_count = integer("frame_count", frame_count, 1)
    if max_steps is not None:
        max_steps = integer("max_steps", max_steps, 0)
    checkpoint_interval = finite_float("checkpoint_interval", checkpoint_interval, minimum=0.0)
    if out is not None:
        require(not Path(out).is_dir(), "out", "a run file path, not a directory", str(out))
        require(Path(out).suffix.lower() not in (".png", ".xdmf"), "out",
                "a run file path other than its picture (.png) and ParaView index (.xdmf)", str(out))
    if frame_interval is not None and frame_count is not None:
        raise ValueError("run: pass frame_interval or frame_count, not both")
    if t_end is not None and frame_count is not None and not t_end / frame_count > 0:
        raise ValueError(f"t_end must be large enough that t_end / frames is a positive time [s], got "
                         f"t_end = {t_end!r} over {frame_count} frame intervals")  # before anything is written
    if resume and out is None:
        raise ValueError("resume=True needs out=, the run file of the interrupted run")
    keep_frames = out is None if keep_frames is None else bool(keep_frames)
    if not keep_frames and out is None:
        raise ValueError("keep_frames=False needs out=: the summary's metrics are computed from the frames")
    device = check_device(device)
    dtype = check_dtype(dtype)
    if dtype is not None:  # into the config: the run file records it and a resume must match it
        overrides["dtype"] = str(dtype).removeprefix("torch.")
    config = resolve_config(scene, t_end=t_end, **overrides)
    _check_memory_before_building(config, device)
    # What shapes the run file besides the config: recorded in its summary, compared on a rerun.
    request = {"frame_count": frame_count, "frame_interval_s": frame_interval, "max_steps": max_steps}
    if out is None:
        with interruptible():
            return _run(config, None, request, frame_interval=frame_interval, frame_count=frame_count,
                        progress=progress, max_steps=max_steps, resume=False, keep_frames=keep_frames, device=device)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with output_lock(out), interruptible():
        check_replaceable(out, config=config_to_dict(config), request=request, pictures=(out.with_suffix(".png"),),
                          overwrite=overwrite, resume=resume)
        return _run(config, out, request, frame_interval=frame_interval, frame_count=frame_count,
                    progress=progress, max_steps=max_steps, resume=resume, keep_frames=keep_frames, device=device,
                    checkpoint_interval=checkpoint_interval)


def _run(config: object, out: Path | None, request: dict, *, frame_interval: float | None, frame_count: int | None,
         progress: bool, max_steps: int | None, resume: bool, keep_frames: bool,
         device: torch.device | None, checkpoint_interval: float = 0.0) -> RunResult:
    """``run`` after its checks (and, writing ``out``, holding its lock)."""
    built = build_scene(config, device=device)
    check_run_memory(built.state.num_particles, built.state.dim, built.solver, shifting=_shifting(config),
                     device=built.state.position.device, what=f"the {built.name} scene")
    output = getattr(config, "output", None)
    if frame_count is not None or (frame_interval is None and isinstance(output, OutputSettings)):
        count = frame_count if frame_count is not None else output.frames
        frame_interval = built.t_end / count
        if not frame_interval > 0:  # underflow: a subnormal t_end
            raise ValueError(f"t_end must be large enough that t_end / frames is a positive time [s], got "
                             f"t_end = {built.t_end!r} over {count} frame intervals")
    like = built.state.position  # the dtype and device of the frames simulate yields
    stats = RunStats()
    output_file = None
    if out is not None:
        output_file = open_run_file(out, particle_type=built.state.kind[built.state.particle_id.argsort()],
                                    config=config_to_dict(config), resume=resume, device=like.device,
                                    checkpoint_interval=checkpoint_interval)
    checkpoint = None if output_file is None else output_file.checkpoint
    frames: list[Frame] | None = None
    if keep_frames:
        frames = [] if checkpoint is None else list(output_file.writer.frames(like=like))
    try:
        for frame in simulate(built, frame_interval=frame_interval, progress=progress, max_steps=max_steps,
                              stats=stats, resume_from=checkpoint,
                              on_checkpoint=None if output_file is None else output_file.save):
            stop_if_interrupted()  # a Ctrl-C Python swallowed somewhere (torchsph.trajectory.interrupt)
            if output_file is not None:
                output_file.writer.append(frame)
            if frames is not None:
                frames.append(frame)
        series = frames if output_file is None else output_file.writer.frames(like=like)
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
            "simulated_time_s": series[-1].time,
            "resumed": checkpoint is not None,
            "resumed_from_frame": None if checkpoint is None else checkpoint.frames - 1,  # its last kept frame
            "resumed_from_step": None if checkpoint is None else checkpoint.step,
            "request": request,
            "metrics": scene_metrics(built, series),
        }
        if output_file is not None:
            output_file.writer.set_summary(summary)
            output_file.finish()
    except SimulationError:
        if output_file is not None:
            output_file.discard()
        raise
    except OSError as exc:  # a write failed (a full disk): kept for a resume where the file is intact
        if output_file is None:
            raise
        raise output_file.failed(exc) from exc
    except BaseException:
        if output_file is not None and output_file.interrupt():
            # info, not warning: the command line says it in its one line, and an API caller gets the exception
            logger.info("run interrupted: kept %s and %s; run again with resume=True (torchsph run ... "
                        "--resume) to continue from the last checkpointed frame", partial_path(out),
                        checkpoint_path(out))
        raise
    picture = None
    if out is not None:
        try:  # <out>.xdmf: the run file opens in ParaView (its name is final only now)
            write_xdmf(out)
        except ValueError as exc:  # e.g. a ':' in the file name; the run file is what matters
            logger.warning("no XDMF index written: %s", exc)
        picture = _save_pictures(built, RunFileFrames(out, like=like), out)
    return RunResult(built, frames if frames is not None else RunFileFrames(out, like=like), summary, out, picture)


def _shifting(config: object) -> bool:
    return bool(getattr(config, "shifting", 0.0))


# The coarse build that sizes a finer scene before its particles are sampled (so an absurd resolution
# is refused at once): a few thousand particles at most, even in 3D.
_COARSE_RESOLUTION = 16
_COARSE_FLUID = 200
_SPACING_LADDER = (256.0, 64.0, 16.0, 4.0)


def _coarse_scene(config: object, key: str, value: float) -> Scene | None:
    try:  # on the CPU whatever the run's device (or torch's default device) is: only its counts are read
        return build_scene(with_overrides(config, **{key: value}), device=torch.device("cpu"))
    except ValueError:  # e.g. below a case's minimum resolution, or no fluid at that spacing
        return None


def _estimated_particles(config: object) -> tuple[str, int, int] | None:
    """``(what sized it, particles, d)`` of a scene finer than a coarse build of it, without sampling it.

    Fluid particles scale as the refinement to the power d, wall particles (a fixed number of layers)
    as its power d - 1, from a coarse build: at ``_COARSE_RESOLUTION`` particles across, or at the
    coarsest of a ladder of multiples of the spacing that still holds ``_COARSE_FLUID`` fluid
    particles. ``None`` for a scene no finer than its coarse build (its own build is as cheap).
    """
    resolution = getattr(config, "resolution", None)
    key = next((name for name in ("spacing", "particle_spacing") if isinstance(getattr(config, name, None), float)),
               None)
    if isinstance(resolution, int) and not isinstance(resolution, bool):
        if resolution <= _COARSE_RESOLUTION:
            return None
        key, value, scale = "resolution", resolution, resolution / _COARSE_RESOLUTION
        coarse = _coarse_scene(config, key, _COARSE_RESOLUTION)
    elif key is not None:
        value = getattr(config, key)
        coarse = None
        for scale in _SPACING_LADDER:
            coarse = _coarse_scene(config, key, value * scale)
            if coarse is not None and int(coarse.state.is_fluid.sum()) >= _COARSE_FLUID:
                break
        else:
            return None
    else:
        return None
    if coarse is None:
        return None
    state = coarse.state
    fluid = int(state.is_fluid.sum())
    count = fluid * scale ** state.dim + (state.num_particles - fluid) * scale ** (state.dim - 1)
    return f"{key} = {value}", int(round(count)), state.dim


def _check_memory_before_building(config: object, device: torch.device | None) -> None:
    """Refuse a scene whose estimated memory exceeds what is available, before sampling its particles."""
    estimate = _estimated_particles(config)
    if estimate is not None:
        what, count, dim = estimate
        check_run_memory(count, dim, config.solver, shifting=_shifting(config), device=device, what=what)


def scene_metrics(scene: Scene, frames: Sequence[Frame]) -> dict:
    """The scene's validation figures (its case's ``metrics``; empty for a case without a reference)."""
    case = case_named(scene.name)
    return case.metrics(scene, frames) if case.metrics is not None else {}


def _save_pictures(scene: Scene, frames: Sequence[Frame], path: Path) -> Path | None:
    """Draw the PNGs beside the run file ``path`` (its last frame, and the case's own); the frame's PNG, or
    ``None`` without matplotlib."""
    try:
        import matplotlib  # noqa: F401 - only whether it is there
    except ImportError:  # the run file is what matters; the pictures can be drawn later (torchsph plot)
        logger.warning("matplotlib is not installed: run file written, no pictures drawn (pip install torchsph[viz])")
        return None
    from torchsph.io.plots import plot_frame
    from torchsph.io.runfile import read_run_file

    picture = plot_frame(read_run_file(path, frames=slice(-1, None)), path.with_suffix(".png"), color_by="pressure")
    pictures = case_named(scene.name).pictures
    if pictures is not None:
        pictures(scene, frames, path)
    return Path(picture)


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


def recipe_from_dict(data: dict) -> DatasetRecipe:
    """A dataset recipe from a parsed TOML document, its scene looked up among the built-in cases."""
    return _generate.recipe_from_dict(data, CASES)


def load_recipe(path: str | Path) -> DatasetRecipe:
    """Read a TOML dataset recipe (a scene file with a ``[dataset]`` table, or a directory holding one,
    :func:`recipe_file`) of a built-in case."""
    return _generate.load_recipe(recipe_file(path), CASES)


def generate_dataset(recipe: DatasetRecipe | str | Path, out: str | Path, **options: Any) -> GenerationReport:
    """Generate the dataset a recipe (or a recipe file) describes into ``out``.

    The options are those of :func:`torchsph.datasets.generate.generate_dataset` (``device="cuda:0"``
    simulates every trajectory there; checked as :func:`check_device` does); recipe files are read
    against the built-in cases.
    """
    options.setdefault("cases", CASES)
    if isinstance(recipe, (str, Path)):
        recipe = recipe_file(recipe)
    if "device" in options:
        options["device"] = check_device(options["device"])
    return _generate.generate_dataset(recipe, out, **options)
