# %% [markdown]
# # Transient Poiseuille flow (Morris, Fox & Zhu 1997)
# Body-force driven flow between two walls, periodic along the channel; the velocity profile is
# compared with the series solution: the error at the last frame is printed, and the profiles at
# five times are drawn against the series (`--plot`, a PNG).

# %%
import argparse

import numpy as np

import torchsph
from torchsph.cases.poiseuille import plot_poiseuille_profiles, poiseuille_velocity

parser = argparse.ArgumentParser()
parser.add_argument("--resolution", type=int, default=20, help="particles across the channel")
parser.add_argument("--t-end", type=float, default=0.5, help="end time [s]")
parser.add_argument("--max-steps", type=int, default=None)
parser.add_argument("--plot", default="poiseuille_2d.png", help="PNG of the profiles against the series")
args = parser.parse_args()

# %%
result = torchsph.run("poiseuille", resolution=args.resolution, t_end=args.t_end, max_steps=args.max_steps)
cfg = result.scene.config
last = result.frames[-1]
fluid = (result.scene.state.kind[result.scene.state.particle_id.argsort()] == 0)
y = last.position[fluid, 1].numpy()
u = last.velocity[fluid, 0].numpy()
exact = poiseuille_velocity(y, last.time, width=cfg.channel_width, body_force=cfg.body_force,
                            viscosity=cfg.viscosity)
print(f"t = {last.time:.3f} s: max |u - u_exact| / u_max = {np.abs(u - exact).max() / cfg.max_velocity:.4f}")

# %%
picks = sorted({round(k * (len(result.frames) - 1) / 5) for k in range(1, 6)})  # five frames after t = 0
profiles = [(result.frames[i].time, result.frames[i].position[fluid, 1].numpy(),
             result.frames[i].velocity[fluid, 0].numpy()) for i in picks]
plot_poiseuille_profiles(profiles, args.plot, width=cfg.channel_width, body_force=cfg.body_force,
                         viscosity=cfg.viscosity, max_velocity=cfg.max_velocity,
                         title=f"Poiseuille, {args.resolution} across: dots torchsph, lines series")
print(f"plot: {args.plot}")
