"""Generate a small LagrangeBench-layout dataset and read training windows from it.

    .venv/bin/python examples/dataset_to_dataloader.py                  # 16 x 16 TGV, 3 + 1 + 1 trajectories
    .venv/bin/python examples/dataset_to_dataloader.py --out data/2D_TGV_try

The full recipes live in ``datasets/``; this builds the same kind of recipe in code, small enough to
run in seconds, then loads it the way a learned-simulator training loop would.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

from torch.utils.data import DataLoader

from torchsph.cases import CASES
from torchsph.datasets.generate import generate_dataset, recipe_from_dict
from torchsph.loader import TrajectoryDataset


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=None, help="dataset directory (default: a temporary one)")
    parser.add_argument("--max-steps", type=int, default=None,
                        help="frames per trajectory minus one, for a quick check (default 20)")
    args = parser.parse_args()
    frames = 20 if args.max_steps is None else max(args.max_steps, 9)  # a window needs 6 + 1 + extra frames
    dt, write_every = 0.004, 2
    recipe = recipe_from_dict({
        "scene": "taylor-green",
        "resolution": 16,
        "solver": {"integrator": "symplectic-euler", "viscosity_form": "normalised"},
        "dataset": {
            "name": "2D_TGV_256_example",
            "dt": dt,
            "write_every": write_every,
            "t_end": frames * dt * write_every,
            "seed": 0,
            "splits": {"train": 3, "valid": 1, "test": 1},
            "initial": {"jitter": 0.1, "relax_iterations": 5},
        },
    }, CASES)
    with tempfile.TemporaryDirectory() as tmp:
        out = args.out if args.out is not None else Path(tmp) / "2D_TGV_256_example"
        report = generate_dataset(recipe, out, progress=False)
        print(f"wrote {out}: seeds {report.metadata.seeds}, failed {report.metadata.failed_seeds}")

        # LagrangeBench training windows: 6 input frames + 1 target + extra frames, stride 1.
        train = TrajectoryDataset(out, "train", input_seq_length=6, extra_seq_length=2)
        loader = DataLoader(train, batch_size=4, shuffle=True)
        batch = next(iter(loader))
        print(f"{len(train)} training windows; a batch of positions {tuple(batch.position.shape)} "
              f"([B, N, L, d]), particle types {tuple(batch.particle_type.shape)}")


if __name__ == "__main__":
    main()
