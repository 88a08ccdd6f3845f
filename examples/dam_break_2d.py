# %% [markdown]
# # Dam break (Martin & Moyce 1952)
# A water column of width a and height 2a collapses in a tank; the surge front is compared with the
# experiment. `python examples/dam_break_2d.py --resolution 25` runs it to T = t sqrt(2g/a) = 3, prints
# the front every 0.5 T and draws it against the experiment (`--plot`, a PNG).

# %%
import argparse

import torchsph
from torchsph.cases.dam_break import dam_break_front, martin_moyce_front
from torchsph.io import plot_front

parser = argparse.ArgumentParser()
parser.add_argument("--resolution", type=int, default=25, help="particles across the column")
parser.add_argument("--max-steps", type=int, default=None, help="stop early (smoke test)")
parser.add_argument("--out", default=None, help="run file to write (HDF5)")
parser.add_argument("--plot", default="dam_break_2d.png", help="PNG of the front against Martin & Moyce")
args = parser.parse_args()

# %%
config = torchsph.default_config("dam-break")
t_end = 3.0 * config.time_scale  # T = 3
result = torchsph.run(config, resolution=args.resolution, t_end=t_end, frame_interval=0.1 * config.time_scale,
                      max_steps=args.max_steps, out=args.out)
times, front = dam_break_front(result.scene, result.frames)
print(f"{result.summary['steps']} steps, {result.summary['particle_steps_per_s']:.3g} particle-steps/s")
for T, Z in zip(times[::5], front[::5]):
    print(f"T = {T:5.2f}  Z = {Z:5.3f}")
print("experiment (T, Z):", martin_moyce_front(max_time=3.0)[::3].tolist())
plot_front(times, front, martin_moyce_front(), args.plot)
print(f"plot: {args.plot}")
