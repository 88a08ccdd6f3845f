# %% [markdown]
# # Taylor–Green vortex, Re = 100
# Periodic unit square; the kinetic energy should decay as exp(2 b t), b = -8 pi^2 nu.

# %%
import argparse
import math

import torchsph

parser = argparse.ArgumentParser()
parser.add_argument("--resolution", type=int, default=30)
parser.add_argument("--t-end", type=float, default=0.5)
parser.add_argument("--max-steps", type=int, default=None)
args = parser.parse_args()

# %%
result = torchsph.run("taylor-green", resolution=args.resolution, t_end=args.t_end, max_steps=args.max_steps,
                      frame_interval=args.t_end / 5)
b = result.scene.config.decay_rate
e0 = float((result.frames[0].velocity ** 2).sum())
for frame in result.frames:
    ratio = float((frame.velocity ** 2).sum()) / e0
    print(f"t = {frame.time:.3f}  E/E0 = {ratio:.4f}  analytic = {math.exp(2 * b * frame.time):.4f}")
