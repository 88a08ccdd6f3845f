"""The ``torchsph`` command line: ``torchsph run SCENE``, ``dataset``, ``render RUN.h5``, ``plot RUN.h5``."""

from __future__ import annotations

import argparse
import contextlib
import difflib
import json
import logging
import os
import re
import sys
import warnings
from pathlib import Path
from typing import Iterator, NoReturn

from torchsph._version import __version__
from torchsph.backend import retain_freed_memory
from torchsph.checks import fail, finite_float, integer, require

_MIN_WINDOW_FRAMES = 8  # torchsph.datasets.generate.MIN_WINDOW_FRAMES, without importing torch for --help


def _scene_help() -> str:
    from torchsph.cases import CASES

    return f"a built-in scene ({', '.join(CASES)}), a TOML scene file or a directory holding one"


def _device_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--device", help="torch device the scene is built and stepped on, e.g. cuda:0 (default cpu)")
    parser.add_argument("--dtype", choices=["float32", "float64"],
                        help="float dtype of the scene (default: the scene's solver dtype)")


def _device(args: argparse.Namespace):
    """``--device`` checked at the front door: an unknown or absent device is a usage error naming the flag."""
    from torchsph.api import check_device

    try:
        return check_device(args.device)
    except ValueError as exc:
        raise ValueError(f"--device: {exc}") from None


_TYPE_NAMES = {"int": "an integer", "float": "a number", "Path": "a path"}


def _suggestion(given: str, names: list[str]) -> str:
    """``"; did you mean X?"`` for the closest of ``names`` (difflib), else ``""``."""
    close = difflib.get_close_matches(given, names, n=1)
    return f"; did you mean {close[0]}?" if close else ""


class _Parser(argparse.ArgumentParser):
    """An ``ArgumentParser`` whose usage errors are one line, ``<prog>: error: <flag> must be <allowed>, got
    <value>``, exit status 2, in place of argparse's usage block and wording (``--help`` shows the usage)."""

    def error(self, message: str) -> "NoReturn":  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {self.one_line(message)}\n")

    def options(self) -> list[str]:
        return [name for action in self._actions for name in action.option_strings]

    def one_line(self, message: str) -> str:
        """argparse's message in the house format, with a close name where a name was mistyped."""
        if match := re.fullmatch(r"argument (\S+): invalid (\w+) value: (.*)", message):
            flag, kind, value = match.groups()
            return f"{flag} must be {_TYPE_NAMES.get(kind, kind)}, got {value}"
        if match := re.fullmatch(r"argument (\S+): invalid choice: (.*?) \(choose from (.*)\)", message):
            flag, value, choices = match.groups()
            names = [c.strip().strip("'\"") for c in choices.split(",")]
            hint = _suggestion(value.strip("'\""), names)
            return f"{flag} must be one of {', '.join(names)}, got {value}{hint}"
        if match := re.fullmatch(r"argument (\S+): expected one argument", message):
            flag = match.group(1)  # also for a value argparse takes for a flag, such as -inf
            return f"{flag} must be followed by a value, got none (a value starting with '-': {flag}=VALUE)"
        if match := re.fullmatch(r"argument (\S+): ignored explicit argument (.*)", message):
            return f"{match.group(1)} takes no value, got {match.group(2)}"
        if match := re.fullmatch(r"the following arguments are required: (.*)", message):
            names = match.group(1).split(", ")
            helps = {name: action.help for action in self._actions if action.help
                     for name in (action.dest, action.metavar, *action.option_strings)}
            first = names[0]
            what = helps.get(first, f"see {self.prog} --help")
            return f"missing {first}: {what}" if len(names) == 1 else f"missing {', '.join(names)} ({first}: {what})"
        if match := re.fullmatch(r"unrecognized arguments: (.*)", message):
            first = match.group(1).split()[0]
            if first.startswith("-"):
                flag = first.split("=", 1)[0]
                hint = _suggestion(flag, self.options())
                return f"{flag} is not an option of {self.prog}{hint or f' (see {self.prog} --help)'}"
            return f"unexpected argument {first!r} (see {self.prog} --help)"
        return " ".join(message.split())


def build_parser() -> argparse.ArgumentParser:
    # No abbreviated flags: --frame would silently mean --frames, and a new flag could change what an
    # abbreviation means; a mistyped flag gets a close-name suggestion instead.
    parser = _Parser(prog="torchsph", description="EISPH fluid solver in PyTorch", allow_abbrev=False)
    parser.add_argument("--version", action="version", version=f"torchsph {__version__}")
    parser.add_argument("--debug", action="store_true",
                        help="on an error, show the traceback (also with the environment variable TORCHSPH_DEBUG=1)")
    sub = parser.add_subparsers(dest="command")
    run = sub.add_parser("run", help="run a scene and write a run file",
                         description="Run a scene; writes an HDF5 run file and a PNG beside it. The run file is "
                                     "--out, else the scene file's [output] path, else runs/<scene file stem>.h5 "
                                     "(runs/<scene name>.h5 for a built-in scene). --frames N writes N + 1 frames, "
                                     "t = 0 included: the states at the first time step at or after each of N + 1 "
                                     "evenly spaced times (the run file records each frame's time); the time "
                                     "steps do not depend on N. A run file written by the same scene, config, "
                                     "--frames and --max-steps is rerun in place; one from another run (or any "
                                     "other file there) is replaced only with --overwrite. One run at a time "
                                     "writes a file (OUT.lock holds its pid).")
    run.add_argument("scene", help=_scene_help())
    run.add_argument("--resolution", type=int, help="particles across the scene's reference length (>= 1; each "
                                                    "scene has its own minimum)")
    run.add_argument("--t-end", type=float, help="end time [s], finite and > 0")
    run.add_argument("--integrator", choices=["symplectic-euler", "rk2", "rk4"])
    run.add_argument("--kernel", choices=["wendland_c2", "wendland_c4", "cubic_spline", "quintic_spline"])
    run.add_argument("--out", type=Path, help="run file (default: the scene file's [output] path, else "
                                              "runs/<scene file stem or scene name>.h5)")
    run.add_argument("--frames", type=int, metavar="N",
                     help="intervals between frames, >= 1: writes N + 1 frames, t = 0 included (default: the "
                          "scene file's [output] frames, else 100)")
    run.add_argument("--max-steps", type=int, help="stop after this many time steps, >= 0 (smoke runs)")
    _device_options(run)
    run.add_argument("--print-config", action="store_true", help="print the full config as TOML and exit")
    run.add_argument("--quiet", action="store_true", help="no progress bar, no log lines")
    run.add_argument("--json", action="store_true", help="print the summary as JSON")
    run.add_argument("--overwrite", action="store_true",
                     help="replace the run file and its pictures even if another scene or config wrote them")
    run.add_argument("--checkpoint-interval", type=float, metavar="SECONDS", default=None,
                     help="least wall time between two checkpoints of the run (OUT.resume.pt), >= 0; 0: after "
                          "every frame (default 2). Ctrl-C keeps every frame written; a kill redoes at most "
                          "this much on --resume")
    run.add_argument("--resume", action="store_true",
                     help="continue an interrupted run from its last complete frame (OUT.partial and "
                          "OUT.resume.pt), bitwise as if uninterrupted; same scene, options and --frames; "
                          "starts from t = 0 when there is nothing to resume")
    dataset = sub.add_parser(
        "dataset", help="generate a LagrangeBench dataset from a recipe",
        description="Generate (or resume) a dataset from a TOML recipe: one committed file per trajectory, "
                    "then {train,valid,test}.h5, metadata.json and force.py. The whole recipe is checked "
                    "before anything is written. Rerun the same command to resume (after Ctrl-C too); on a "
                    "finished dataset it writes nothing, or only metadata.json when --statistics (or the "
                    "recipe's statistics key) changed. --trajectories/--resolution/--t-end/--dtype make a "
                    "quick dataset, recorded as recipe_overrides in generation.json and metadata.json (not "
                    "the recipe's dataset). Under torchrun the trajectories are sharded over the ranks.")
    dataset.add_argument("recipe", type=Path, help="a TOML recipe (scene keys plus a [dataset] table), "
                                                   "e.g. datasets/tgv2d/recipe.toml, or a directory holding "
                                                   "recipe.toml")
    dataset.add_argument("--out", type=Path, required=True,
                         help="dataset directory (name it like 2D_TGV_2500_1kevery10 for LagrangeBench)")
    dataset.add_argument("--trajectories", type=int, metavar="K",
                         help="total trajectories, spread over the splits in the recipe's proportions (>= 3: "
                              "at least one per split; split recipes only)")
    dataset.add_argument("--resolution", type=int, metavar="R",
                         help="replaces the scene's resolution (particles across its reference length; "
                              "particle_spacing = 1 m / R for dam-break-tank and reverse-poiseuille); >= 1, "
                              "each scene has its own minimum")
    dataset.add_argument("--t-end", type=float, metavar="T",
                         help=f"end time [s] instead of the recipe's, finite and > 0; frames follow from the "
                              f"recipe's frame spacing and every trajectory (every split of a time split, "
                              f"scaled to fit) needs >= {_MIN_WINDOW_FRAMES} frames")
    dataset.add_argument("--statistics", choices=["train", "all"],
                         help="splits the vel/acc statistics of metadata.json pool: train (the recipe default) "
                              "or all three, as the published LagrangeBench datasets")
    dataset.add_argument("--seed", type=int, help="base seed (trajectory k uses seed + k)")
    dataset.add_argument("--workers", type=int, default=1, help="local worker processes (default 1)")
    dataset.add_argument("--batch-size", metavar="B",
                         help="trajectories (chains) stepped together as one batched state per process, or "
                              "auto (default: the recipe's [dataset] batch_size, else about 24000 particles a "
                              "batch); changes no array")
    dataset.add_argument("--device", help="torch device every trajectory is simulated on, e.g. cuda:0 "
                                          "(default cpu)")
    dataset.add_argument("--dtype", choices=["float32", "float64"],
                         help="float dtype of the runs (default: the recipe's solver dtype; part of the recipe)")
    dataset.add_argument("--quiet", action="store_true", help="no progress bars, no log lines")
    dataset.add_argument("--json", action="store_true", help="print the report as JSON")
    render = sub.add_parser("render", help="animate a run file as a GIF or MP4",
                            description="Animate every frame of a run file: fluid coloured by a field, walls "
                                        "grey (3D: projected onto x-z). MP4 needs ffmpeg (pip install "
                                        "imageio-ffmpeg).")
    render.add_argument("run_file", type=Path, help="a run file (RUN.h5) written by torchsph run")
    render.add_argument("--color-by", choices=["velocity", "pressure", "density"], default="velocity",
                        help="colour of the fluid: speed |u| [m/s], pressure [Pa] or density [kg/m^3] "
                             "(default velocity)")
    render.add_argument("--out", type=Path, help="movie.gif or movie.mp4 (default: RUN.gif beside the run file)")
    render.add_argument("--fps", type=float, default=20.0, help="frames per second (default 20)")
    render.add_argument("--quiet", action="store_true", help="no progress bar, no log lines, no output")
    render.add_argument("--json", action="store_true", help="print the written path as JSON")
    plot = sub.add_parser("plot", help="plot a run's validation curve against its reference",
                          description="Plot the scene's validation curve against its reference from a run file: "
                                      "front vs Martin & Moyce (dam-break), velocity profiles vs the series "
                                      "solution (poiseuille), kinetic-energy decay vs analytic (taylor-green), "
                                      "pressure vs hydrostatic (hydrostatic).")
    plot.add_argument("run_file", type=Path, help="a run file (RUN.h5) written by torchsph run")
    plot.add_argument("--out", type=Path, help="PNG (default: RUN_validation.png beside the run file)")
    plot.add_argument("--quiet", action="store_true", help="no log lines, no output")
    plot.add_argument("--json", action="store_true", help="print the written path as JSON")
    for command in (run, dataset, render, plot):  # also after the subcommand; SUPPRESS keeps the top-level value
        command.allow_abbrev = False
        command.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                             help="on an error, show the traceback")
    return parser


def _output(args: argparse.Namespace, config: object, name: str) -> tuple[Path, str, int]:
    """The run file, what named it (for messages) and the frame count: the command line's, else the
    scene's ``[output]`` table's, else defaults."""
    from torchsph.api import scene_file
    from torchsph.cases.custom import OutputSettings

    output = getattr(config, "output", None)
    output = output if isinstance(output, OutputSettings) else None
    frames = args.frames if args.frames is not None else (output.frames if output is not None else 100)
    if args.out is not None:
        return args.out, "--out", frames
    if output is not None and output.path is not None:
        return Path(output.path), "output.path", frames
    # The one rule: a scene file's stem names its run (several files may describe one scene), a built-in
    # scene's name names its run.
    from torchsph.cases import CASES

    stem = name if str(args.scene) in CASES else scene_file(args.scene).stem
    return Path("runs") / f"{stem}.h5", "the default run file", frames


def _output_file(field: str, path: Path, *, run_file: bool = False) -> Path:
    """``path`` checked before any compute: not a directory, its folder writable (and made, except for a run
    file: ``torchsph.run`` makes it once the run is found to fit); ``field`` names where it came from
    (``--out``). A run file's name leaves room for its picture and ParaView index."""
    require(not path.is_dir(), field, "a file path, not a directory", str(path))
    if run_file:
        require(path.suffix.lower() not in (".png", ".xdmf"), field,
                "a run file path other than its picture (.png) and ParaView index (.xdmf)", str(path))
    folder = next(parent for parent in path.absolute().parents if parent.exists())
    require(folder.is_dir(), field, f"a path through directories ({folder} is a file)", str(path))
    require(os.access(folder, os.W_OK), field, f"a path this user can write ({folder} is not writable)", str(path))
    if not run_file:
        path.parent.mkdir(parents=True, exist_ok=True)
    return path


def _check_run_options(args: argparse.Namespace) -> None:
    """The numbers of ``torchsph run`` checked at the front door, each message naming its flag."""
    if args.t_end is not None:
        finite_float("--t-end", args.t_end, positive=True)
    if args.frames is not None:
        integer("--frames", args.frames, 1)  # the rule of a scene file's [output] frames
    if args.max_steps is not None:
        integer("--max-steps", args.max_steps, 0)
    if args.resolution is not None:
        integer("--resolution", args.resolution, 1)  # each scene's config holds its own, higher minimum
    if args.checkpoint_interval is not None:
        finite_float("--checkpoint-interval", args.checkpoint_interval, minimum=0.0)


def _run(args: argparse.Namespace) -> int:
    from torchsph.api import CHECKPOINT_INTERVAL, resolve_config, run
    from torchsph.io.resume import OutputExists
    from torchsph.scene.files import config_to_toml, scene_name

    _check_run_options(args)
    device = _device(args)
    config = resolve_config(args.scene, resolution=args.resolution, t_end=args.t_end, integrator=args.integrator,
                            kernel=args.kernel)
    if args.print_config:
        sys.stdout.write(config_to_toml(config))
        return 0
    name = scene_name(config)
    out, field, frames = _output(args, config, name)
    _output_file(field, out, run_file=True)
    try:
        interval = CHECKPOINT_INTERVAL if args.checkpoint_interval is None else args.checkpoint_interval
        result = run(config, out=out, frame_count=frames, progress=not args.quiet, resume=args.resume,
                     max_steps=args.max_steps, device=device, dtype=args.dtype, overwrite=args.overwrite,
                     checkpoint_interval=interval)
    except OutputExists as exc:
        raise exc.asking("--overwrite") from None
    except KeyboardInterrupt:
        print(f"torchsph: interrupted; rerun the same command with --resume to continue {out}", file=sys.stderr)
        return 130
    s = result.summary
    picture = None if result.picture is None else str(result.picture)
    if args.json:
        print(json.dumps({**s, "run_file": str(out), "picture": picture}, indent=2))
    elif not args.quiet:
        print(f"{name}: {s['num_particles']} particles ({s['num_fluid']} fluid), {s['steps']} steps, "
              f"t = {s['simulated_time_s']:.4g} s")
        print(f"wall time {s['wall_time_s']:.1f} s, {s['particle_steps_per_s']:.3g} particle-steps/s")
        for key, value in s["metrics"].items():
            print(f"  {key}: {value:.4g}")
        if s["resumed"]:
            print(f"resumed from frame {s['resumed_from_frame']} (step {s['resumed_from_step']})")
        print(f"run file: {out}" + (f" (picture: {picture})" if picture is not None else ""))
    return 0


_DATASET_FLAGS = {"trajectories": "--trajectories", "resolution": "--resolution", "t_end": "--t-end",
                  "dtype": "--dtype"}


def _dataset(args: argparse.Namespace) -> int:
    from torchsph.api import load_recipe, recipe_file
    from torchsph.datasets.generate import generate_dataset

    device = _device(args)
    recipe_path = recipe_file(args.recipe)
    if args.trajectories is not None:
        integer("--trajectories", args.trajectories, 3)
    if args.resolution is not None:
        integer("--resolution", args.resolution, 1)  # each scene's config holds its own, higher minimum
    if args.t_end is not None:
        finite_float("--t-end", args.t_end, positive=True)
    if args.seed is not None:
        integer("--seed", args.seed, 0)
    integer("--workers", args.workers, 1)
    batch_size = args.batch_size
    if batch_size is not None and batch_size != "auto":
        try:
            batch_size = int(batch_size)
        except ValueError:
            batch_size = 0  # not a number: answered as out of range
        if batch_size < 1:
            fail("--batch-size", 'an integer >= 1 or "auto"', args.batch_size)
    require(not args.out.exists() or args.out.is_dir(), "--out", "a dataset directory, not a file", str(args.out))
    recipe = load_recipe(recipe_path).with_overrides(trajectories=args.trajectories, resolution=args.resolution,
                                                     t_end=args.t_end, dtype=args.dtype, names=_DATASET_FLAGS)
    try:
        report = generate_dataset(recipe, args.out, seed=args.seed, workers=args.workers, progress=not args.quiet,
                                  device=device, statistics=args.statistics, batch_size=batch_size)
    except KeyboardInterrupt:
        print(f"torchsph: interrupted; rerun the same command to resume {args.out}", file=sys.stderr)
        return 130
    if report.metadata is None:  # a torchrun rank other than 0: rank 0 reports
        return 0
    summary = {
        "directory": str(report.directory),
        "splits": {split: list(seeds) for split, seeds in report.split_seeds.items()},
        "failed_seeds": list(report.failed_seeds),
        "generated": len(report.generated),
        "skipped": len(report.skipped),
        "merge": report.merge,
        "statistics_splits": list(report.metadata.statistics_splits or ()),
        "recipe_overrides": dict(recipe.overrides),
        "num_particles_max": report.metadata.num_particles_max,
        "batch_size": report.batch_size,
    }
    if args.json:
        print(json.dumps(summary, indent=2))
    elif not args.quiet:
        counts = ", ".join(f"{split} {len(seeds)}" for split, seeds in report.split_seeds.items())
        print(f"dataset {report.directory}: {counts} trajectories; generated {len(report.generated)}, "
              f"resumed past {len(report.skipped)}")
        statistics = "+".join(report.metadata.statistics_splits or ())
        print({"merged": f"metadata.json written; statistics of {statistics}",
               "restated": f"metadata.json restated with the statistics of {statistics}; split files untouched",
               "unchanged": "already finished: nothing written"}[report.merge])
        if recipe.overrides:
            print("not the recipe's dataset: recipe_overrides "
                  + ", ".join(f"{key} = {value}" for key, value in recipe.overrides))
        if report.failed_seeds:
            print(f"left out (blew up): seeds {list(report.failed_seeds)}")
    return 0


def _report_path(args: argparse.Namespace, path: Path) -> None:
    """Print the written path (a JSON object under --json, nothing under --quiet)."""
    if args.json:
        print(json.dumps({"run_file": str(args.run_file), "path": str(path)}, indent=2))
    elif not args.quiet:
        print(path)


def _check_run_file(path: Path) -> None:
    """``path`` an HDF5 file that opens (checked before any plotting)."""
    import h5py

    if not path.is_file():
        raise ValueError(f"run file not found: {path}" if not path.exists() else
                         f"run file {path} is a directory, not a run file (RUN.h5)")
    try:
        with h5py.File(path, "r"):
            pass
    except OSError as exc:
        raise ValueError(f"{path} is not a readable run file (HDF5): {_one_line(str(exc))}") from None


def _render(args: argparse.Namespace) -> int:
    from torchsph.io.render import render_run

    finite_float("--fps", args.fps, positive=True)
    if args.out is not None:
        require(args.out.suffix.lower() in (".gif", ".mp4"), "--out", "a .gif or .mp4 file", str(args.out))
    _check_run_file(args.run_file)
    out = args.out if args.out is not None else args.run_file.with_suffix(".gif")
    _output_file("--out" if args.out is not None else "the default movie", out)
    try:
        path = render_run(args.run_file, out, color_by=args.color_by, fps=args.fps, progress=not args.quiet)
    except ImportError as exc:  # matplotlib missing
        raise RuntimeError(str(exc)) from exc
    _report_path(args, path)
    return 0


def _plot(args: argparse.Namespace) -> int:
    from torchsph.api import plot_validation

    _check_run_file(args.run_file)
    out = args.out if args.out is not None else args.run_file.with_name(f"{args.run_file.stem}_validation.png")
    _output_file("--out" if args.out is not None else "the default picture", out)
    try:
        path = plot_validation(args.run_file, out)
    except ImportError as exc:  # matplotlib missing
        raise RuntimeError(str(exc)) from exc
    _report_path(args, path)
    return 0


def _one_line(message: str) -> str:
    """A message on one line (h5py's and some libraries' span several)."""
    return " ".join(message.split())


def _os_error_line(exc: OSError) -> str:
    """``<what went wrong>: <file>`` for an ``OSError`` naming a file, else its text on one line."""
    if exc.filename is not None and exc.strerror:
        target = exc.filename if exc.filename2 is None else f"{exc.filename} -> {exc.filename2}"
        return _one_line(f"{exc.strerror}: {target}")
    return _one_line(str(exc))


def _parse(parser: argparse.ArgumentParser, argv: list[str] | None) -> argparse.Namespace:
    """``parser.parse_args``, an unknown flag reported by its own subcommand (which knows the close names)."""
    args, extras = parser.parse_known_args(argv)
    if extras:
        commands = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction)).choices
        command = commands.get(args.command, parser)
        command.error(f"unrecognized arguments: {' '.join(extras)}")
    return args


def _debugging(args: argparse.Namespace) -> bool:
    """``--debug`` or ``TORCHSPH_DEBUG=1``: tracebacks and Python's own warning format."""
    return bool(args.debug) or os.environ.get("TORCHSPH_DEBUG", "") not in ("", "0")


@contextlib.contextmanager
def _one_line_warnings(args: argparse.Namespace) -> Iterator[None]:
    """Python warnings as ``torchsph: warning: <message>``, one line each (not file, line and source),
    unless ``--debug``; restored afterwards, since ``main`` also runs inside other programs."""
    if _debugging(args):
        yield
        return
    with warnings.catch_warnings():
        def show(message, category, filename, lineno, file=None, line=None) -> None:
            print(f"torchsph: warning: {_one_line(str(message))}", file=sys.stderr if file is None else file)

        warnings.showwarning = show
        yield


def main(argv: list[str] | None = None) -> int:
    """Run the command line; an error is one line on stderr (exit 2; 1 for a blow-up), with its traceback
    under ``--debug`` or ``TORCHSPH_DEBUG=1``."""
    parser = build_parser()
    args = _parse(parser, argv)
    if args.command is None:
        parser.print_help()
        return 0
    logging.basicConfig(level=logging.WARNING if getattr(args, "quiet", False) else logging.INFO,
                        format="%(levelname)s %(name)s: %(message)s")
    if args.command in ("run", "dataset"):
        retain_freed_memory()  # a process of its own: freed step temporaries are reused (torchsph.backend.memory)
    try:
        with _one_line_warnings(args):
            if args.command == "run":
                return _run(args)
            if args.command == "dataset":
                return _dataset(args)
            if args.command == "render":
                return _render(args)
            if args.command == "plot":
                return _plot(args)
    except (ValueError, OSError, RuntimeError) as exc:  # h5py's errors are OSErrors
        if _debugging(args):
            raise
        if isinstance(exc, ValueError):
            parser.exit(2, f"torchsph: error: {_one_line(str(exc))}\n")
        if isinstance(exc, OSError):
            parser.exit(2, f"torchsph: error: {_os_error_line(exc)}\n")
        parser.exit(1, f"torchsph: {exc}\n")  # SimulationError: a blow-up, reported, nothing written
    return 0


if __name__ == "__main__":
    sys.exit(main())
