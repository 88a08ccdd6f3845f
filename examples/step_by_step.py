# %% [markdown]
# # The pieces by hand: scene -> particles -> neighbour pairs -> EISPH step -> integrator
# What `torchsph.run` does, written out, for users who embed the step in their own loop.

# %%
import argparse

import torch

import torchsph
from torchsph.integrate.setup import build_step
from torchsph.neighbours import build_verlet_list

parser = argparse.ArgumentParser()
parser.add_argument("--max-steps", type=int, default=50)
args = parser.parse_args()

# %%
scene = torchsph.build_scene(torchsph.default_config("dam-break"))
state = scene.state  # ParticleState: position [N, 2] [m], velocity, mass, density, pressure, kind
kernel = scene.kernel
integrator = torchsph.integrator_from_name("rk2", build_step(scene))  # an nn.Module around EISPHStep
skin = 0.4 * kernel.support_radius
verlet = build_verlet_list(state.position, cutoff=kernel.support_radius, skin=skin)
dt = 1e-4  # [s]
with torch.no_grad():
    for step in range(args.max_steps):
        if verlet.needs_rebuild(state.position):
            verlet = build_verlet_list(state.position, cutoff=kernel.support_radius, skin=skin)
        result = integrator(state, verlet.pairs, dt)  # StepResult(state, fields, dt)
        state = result.state
fluid = state.is_fluid
print(f"t = {state.time:.4f} s, max fluid speed {state.velocity[fluid].norm(dim=1).max():.3f} m/s, "
      f"{int(result.fields.free_surface.sum())} free-surface particles")
