"""Regenerate ``tests/data/tiny_lagrangebench/``: a few-kB LagrangeBench-layout fixture.

The trajectories are analytic, so no solver is involved: four fluid particles in
uniform rotation about a centre that drifts through the periodic unit box
(crossing its faces, so the minimum-image and wrap code paths are exercised), one
fixed wall particle and one moving-wall particle that drifts with the centre.

    position_i(t) = mod(c0 + U t + R(phase + omega t) (r_i cos a_i, r_i sin a_i), 1)

Splits: train 2 trajectories (phase 0 and 0.3 rad), valid 1 (0.6), test 1 (0.9),
each T = 126 frames, frame interval 0.04 s (dt = 1e-3 s, write_every = 40) -- the
2D TGV frame count, so the LagrangeBench window counts of datasets.md apply.

Statistics: the training split's (the writer's default rule, ``statistics_splits``).

Usage: ``python tests/data/make_tiny_dataset.py [OUTPUT_DIR]``; to rewrite only ``metadata.json`` (the
split files untouched), ``torchsph.datasets.restate_metadata(OUTPUT_DIR, "train")``.  The tests import
this file and compare a fresh regeneration against the committed files.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np

from torchsph.datasets import DatasetMetadata, LagrangeBenchWriter, default_connectivity_radius

NUM_FRAMES = 126
DT = 1.0e-3  # [s] nominal solver step
WRITE_EVERY = 40  # -> frame interval 0.04 s
OMEGA = 2.0 * math.pi / 2.5  # [rad/s]
DRIFT = (0.3, 0.1)  # [m/s] centre velocity
CENTRE0 = (0.5, 0.5)  # [m]
RADII = (0.05, 0.1, 0.15, 0.2)  # [m] fluid particle radii about the centre
SPLIT_PHASES = {"train": (0.0, 0.3), "valid": (0.6,), "test": (0.9,)}
# ParticleKind codes: 4 fluid, 1 wall, 1 moving wall.
KINDS = np.array([0, 0, 0, 0, 1, 2], dtype=np.int64)
WALL_POSITION = (0.05, 0.95)  # [m]
LID_OFFSET = (0.0, -0.3)  # [m] moving wall relative to the centre


def tiny_metadata() -> DatasetMetadata:
    """Fixed metadata of the fixture (derived keys are filled by the writer)."""
    dx = 0.1
    return DatasetMetadata(
        dim=2,
        dx=dx,
        dt=DT,
        write_every=WRITE_EVERY,
        bounds=((0.0, 1.0), (0.0, 1.0)),
        default_connectivity_radius=default_connectivity_radius(dx),
        periodic_boundary_conditions=(True, True, True),
        case="ROT",
        solver="analytic",
        density_evolution=False,
        t_end=(NUM_FRAMES - 1) * DT * WRITE_EVERY,
        viscosity=0.0,
        scheme="analytic uniform rotation + drift",
    )


def rotating_trajectory(phase: float, num_frames: int = NUM_FRAMES) -> tuple[np.ndarray, np.ndarray]:
    """Analytic trajectory: position float64 [T, 6, 2] wrapped into [0, 1), ParticleKind codes [6]."""
    t = np.arange(num_frames, dtype=np.float64) * DT * WRITE_EVERY  # [s]
    centre = np.asarray(CENTRE0)[None, :] + np.asarray(DRIFT)[None, :] * t[:, None]  # [T, 2]
    position = np.empty((num_frames, KINDS.shape[0], 2))
    for i, radius in enumerate(RADII):
        angle = phase + i * math.pi / 2 + OMEGA * t
        position[:, i, 0] = centre[:, 0] + radius * np.cos(angle)
        position[:, i, 1] = centre[:, 1] + radius * np.sin(angle)
    position[:, 4] = np.asarray(WALL_POSITION)
    position[:, 5] = centre + np.asarray(LID_OFFSET)
    return np.mod(position, 1.0), KINDS.copy()


def write_tiny_dataset(directory: Path) -> DatasetMetadata:
    """Write the fixture into ``directory`` (which must not already hold split files)."""
    writer = LagrangeBenchWriter(directory, tiny_metadata())
    for split, phases in SPLIT_PHASES.items():
        for phase in phases:
            position, kinds = rotating_trajectory(phase)
            writer.append(split, position, kinds)
    return writer.finalize()


def main(argv: list[str]) -> None:
    out = Path(argv[1]) if len(argv) > 1 else Path(__file__).resolve().parent / "tiny_lagrangebench"
    for split in SPLIT_PHASES:
        (out / f"{split}.h5").unlink(missing_ok=True)  # regenerate from scratch, never append
    write_tiny_dataset(out)


if __name__ == "__main__":
    main(sys.argv)
