# %% [markdown]
# # Transient Poiseuille flow (Morris, Fox & Zhu 1997)
# Body-force driven flow between two walls, periodic along the channel; the velocity profile is
# compared with the series solution.

# %%
import argparse

import numpy as np

import torchsph
from torchsph.cases.poiseuille import poiseuille_velocity

parser = argparse.ArgumentParser()
parser.add_argument("--resolution", type=int, default=20, help="particles across the channel")
parser.add_argument("--t-end", type=float, default=0.5, help="end time [s]")
parser.add_argument("--max-steps", type=int, default=None)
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
