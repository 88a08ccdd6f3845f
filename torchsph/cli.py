"""The ``torchsph`` command line: ``torchsph run SCENE``."""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

from torchsph._version import __version__



def _scene_help() -> str:
    from torchsph.scene.scenes import SCENES

    return f"a built-in scene ({', '.join(SCENES)}) or a TOML scene file"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="torchsph", description="EISPH fluid solver in PyTorch")
    parser.add_argument("--version", action="version", version=f"torchsph {__version__}")
    sub = parser.add_subparsers(dest="command")
    run = sub.add_parser("run", help="run a scene and write a run file",
                         description="Run a scene; writes an HDF5 run file and a PNG beside it.")
    run.add_argument("scene", help=_scene_help())
    run.add_argument("--resolution", type=int, help="particles across the scene's reference length")
    run.add_argument("--t-end", type=float, help="end time [s]")
    run.add_argument("--integrator", choices=["symplectic-euler", "rk2", "rk4"])
    run.add_argument("--kernel", choices=["wendland_c2", "wendland_c4", "cubic_spline", "quintic_spline"])
    run.add_argument("--out", type=Path, help="run file (default: runs/SCENE.h5)")
    run.add_argument("--frames", type=int, default=100, help="number of frames to write (default 100)")
    run.add_argument("--print-config", action="store_true", help="print the full config as TOML and exit")
    run.add_argument("--quiet", action="store_true", help="no progress bar, no log lines")
    run.add_argument("--json", action="store_true", help="print the summary as JSON")
    dataset = sub.add_parser(
        "dataset", help="generate a LagrangeBench dataset from a recipe",
        description="Generate (or resume) a dataset from a TOML recipe: one committed file per trajectory, "
                    "then {train,valid,test}.h5, metadata.json and force.py. Rerun the same command to resume. "
                    "Under torchrun the trajectories are sharded over the ranks.")
    dataset.add_argument("recipe", type=Path, help="a TOML recipe (scene keys plus a [dataset] table), "
                                                   "e.g. datasets/tgv2d/recipe.toml")
    dataset.add_argument("--out", type=Path, required=True,
                         help="dataset directory (name it like 2D_TGV_2500_10kevery16 for LagrangeBench)")
    dataset.add_argument("--trajectories", type=int, help="total trajectories, spread over the splits in the "
                                                         "recipe's proportions (>= 3)")
    dataset.add_argument("--seed", type=int, help="base seed (trajectory k uses seed + k)")
    dataset.add_argument("--workers", type=int, default=1, help="local worker processes (default 1)")
    dataset.add_argument("--quiet", action="store_true", help="no progress bars, no log lines")
    dataset.add_argument("--json", action="store_true", help="print the report as JSON")
    return parser


def _run(args: argparse.Namespace) -> int:
    from torchsph.api import resolve_config, run
    from torchsph.scene.files import config_to_toml, scene_name

    config = resolve_config(args.scene, resolution=args.resolution, t_end=args.t_end, integrator=args.integrator,
                            kernel=args.kernel)
    if args.print_config:
        sys.stdout.write(config_to_toml(config))
        return 0
    name = scene_name(config)
    out = args.out if args.out is not None else Path("runs") / f"{name}.h5"
    out.parent.mkdir(parents=True, exist_ok=True)
    from torchsph.scene.scenes import build_scene
    t_end = build_scene(config).t_end if args.t_end is None else args.t_end
    result = run(config, out=out, frame_interval=t_end / max(args.frames, 1), progress=not args.quiet)
    s = result.summary
    if args.json:
        print(json.dumps({**s, "run_file": str(out)}, indent=2))
    elif not args.quiet:
        print(f"{name}: {s['num_particles']} particles ({s['num_fluid']} fluid), {s['steps']} steps, "
              f"t = {s['simulated_time_s']:.4g} s")
        print(f"wall time {s['wall_time_s']:.1f} s, {s['particle_steps_per_s']:.3g} particle-steps/s")
        for key, value in s["metrics"].items():
            print(f"  {key}: {value:.4g}")
        print(f"run file: {out} (picture: {out.with_suffix('.png')})")
    return 0


def _dataset(args: argparse.Namespace) -> int:
    from torchsph.datasets.generate import generate_dataset

    report = generate_dataset(args.recipe, args.out, trajectories=args.trajectories, seed=args.seed,
                              workers=args.workers, progress=not args.quiet)
    if report.metadata is None:  # a torchrun rank other than 0: rank 0 reports
        return 0
    summary = {
        "directory": str(report.directory),
        "splits": {split: list(seeds) for split, seeds in report.split_seeds.items()},
        "failed_seeds": list(report.failed_seeds),
        "generated": len(report.generated),
        "skipped": len(report.skipped),
        "num_particles_max": report.metadata.num_particles_max,
    }
    if args.json:
        print(json.dumps(summary, indent=2))
    elif not args.quiet:
        counts = ", ".join(f"{split} {len(seeds)}" for split, seeds in report.split_seeds.items())
        print(f"dataset {report.directory}: {counts} trajectories; generated {len(report.generated)}, "
              f"resumed past {len(report.skipped)}")
        if report.failed_seeds:
            print(f"left out (blew up): seeds {list(report.failed_seeds)}")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 0
    logging.basicConfig(level=logging.WARNING if getattr(args, "quiet", False) else logging.INFO,
                        format="%(levelname)s %(name)s: %(message)s")
    try:
        if args.command == "run":
            return _run(args)
        if args.command == "dataset":
            return _dataset(args)
    except ValueError as exc:
        parser.exit(2, f"torchsph: error: {exc}\n")
    except RuntimeError as exc:  # SimulationError: a blow-up, reported, nothing written
        parser.exit(1, f"torchsph: {exc}\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
