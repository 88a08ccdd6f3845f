# %% [markdown]
# # Taylor–Green vortex, Re = 100
# Periodic unit square; the kinetic energy should decay as exp(2 b t), b = -8 pi^2 nu.
# Prints E/E0 against the analytic decay at each frame and draws both (`--plot`, a PNG).

# %%
import argparse
import math

import torchsph

parser = argparse.ArgumentParser()
parser.add_argument("--resolution", type=int, default=30)
parser.add_argument("--t-end", type=float, default=0.5)
parser.add_argument("--max-steps", type=int, default=None)
parser.add_argument("--plot", default="taylor_green_2d.png", help="PNG of E/E0 against the analytic decay")
args = parser.parse_args()

# %%
result = torchsph.run("taylor-green", resolution=args.resolution, t_end=args.t_end, max_steps=args.max_steps,
                      frame_interval=args.t_end / 5)
b = result.scene.config.decay_rate
e0 = float((result.frames[0].velocity ** 2).sum())
times, ratios = [], []
for frame in result.frames:
    times.append(frame.time)
    ratios.append(float((frame.velocity ** 2).sum()) / e0)
    print(f"t = {frame.time:.3f}  E/E0 = {ratios[-1]:.4f}  analytic = {math.exp(2 * b * frame.time):.4f}")

# %%
from torchsph.io import plot_curves

fine = [times[-1] * i / 100 for i in range(101)]
plot_curves([("torchsph", times, ratios, "o"), ("analytic exp(2bt)", fine, [math.exp(2 * b * t) for t in fine], "k-")],
            args.plot, xlabel="t [s]", ylabel="E / E0", title=f"Taylor–Green, Re = 100, {args.resolution}²", logy=True)
print(f"plot: {args.plot}")
