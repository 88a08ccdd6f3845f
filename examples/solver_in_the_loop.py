"""Solver in the loop: train a small network so that a coarse solver follows a fine one.

    .venv/bin/python examples/solver_in_the_loop.py            # 30 epochs; writes solver_in_the_loop.png
    .venv/bin/python examples/solver_in_the_loop.py --plot loss.png

The flow is the start-up of plane Poiseuille flow (Morris et al. 1997), 10 particles across the
channel. The fine solver is RK4 with four substeps per frame; the coarse one is one symplectic-Euler
step per frame, at the viscous time-step limit. A per-particle network (inputs: the velocity and the
kernel-weighted mean velocity of the neighbours relative to it, over the peak velocity) returns an
acceleration that ``EISPHStep`` adds to its provisional acceleration (``learned_acceleration``,
after Um et al. 2020). Each epoch backpropagates through the whole corrected coarse rollout
(``torchsph.rollout``, checkpointed) against the fine positions; the printed rollout error falls
epoch by epoch.
"""

from __future__ import annotations

import argparse

import torch
from torch import nn

import torchsph
from torchsph.cases.poiseuille import PoiseuilleConfig
from torchsph.integrate.setup import build_step
from torchsph.learning import rebuild_pairs
from torchsph.neighbours import NeighbourPairs
from torchsph.particles import ParticleState
from torchsph.sph.scatter import sum_over_neighbours


class Correction(nn.Module):
    """A per-particle acceleration correction [m/s^2] from local velocity features."""

    def __init__(self, kernel, velocity_scale: float, acceleration_scale: float) -> None:
        super().__init__()
        self.kernel = kernel
        self.velocity_scale = velocity_scale
        self.acceleration_scale = acceleration_scale
        self.net = nn.Sequential(nn.Linear(4, 32), nn.Tanh(), nn.Linear(32, 2)).double()
        nn.init.zeros_(self.net[-1].weight)  # start as the plain coarse solver
        nn.init.zeros_(self.net[-1].bias)

    def forward(self, state: ParticleState, pairs: NeighbourPairs) -> torch.Tensor:
        w = self.kernel.w(pairs.dist).unsqueeze(1)
        u = state.velocity
        relative = sum_over_neighbours(w * (u[pairs.sender] - u[pairs.receiver]), pairs, state.num_particles)
        weight = sum_over_neighbours(w, pairs, state.num_particles).clamp_min(1e-12)
        features = torch.cat([u, relative / weight], dim=1) / self.velocity_scale
        return self.acceleration_scale * self.net(features)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--max-steps", type=int, default=None, help="training epochs (default 30)")
    parser.add_argument("--plot", default="solver_in_the_loop.png", help="PNG of the rollout error per epoch")
    args = parser.parse_args()
    epochs = 30 if args.max_steps is None else args.max_steps
    torch.manual_seed(0)

    config = PoiseuilleConfig(resolution=10)
    scene = torchsph.build_scene(config)
    pairs_fn = rebuild_pairs(scene.kernel.support_radius, domain=scene.domain)
    # dt at the viscous limit 0.125 h^2 / nu (2.1 ms here): the coarse solver's error is systematic.
    frames, dt, substeps = 60, 2e-3, 4

    def observe(state: ParticleState) -> torch.Tensor:
        return state.position

    fine = torchsph.integrator_from_name("rk4", build_step(scene))
    with torch.no_grad():  # the fine trajectory, one state per frame
        reference = [scene.state]
        for _ in range(frames):
            reference.append(torchsph.rollout(fine, reference[-1], substeps, dt=dt / substeps,
                                              pairs_fn=pairs_fn).state)
    target = torch.stack([s.position for s in reference[1:]])  # [T, N, 2] [m]

    correction = Correction(scene.kernel, velocity_scale=config.max_velocity,
                            acceleration_scale=config.body_force)
    coarse = torchsph.integrator_from_name("symplectic-euler", build_step(scene).replace(learned_acceleration=correction))
    optimiser = torch.optim.Adam(correction.parameters(), lr=2e-3)
    schedule = torch.optim.lr_scheduler.ExponentialLR(optimiser, gamma=0.95)

    def rollout_error() -> float:
        """RMS position error over the whole trajectory, in particle spacings."""
        with torch.no_grad():
            positions = torchsph.rollout(coarse, scene.state, frames, dt=dt, pairs_fn=pairs_fn,
                                         observe=observe).observations
        error = scene.domain.minimum_image((positions - target).reshape(-1, 2))
        return float(error.square().sum(dim=1).mean().sqrt()) / scene.particle_spacing

    history = [rollout_error()]
    print(f"epoch   0: rollout RMS error {history[0]:.4e} dx (plain coarse solver)")
    for epoch in range(1, epochs + 1):
        # Backprop through the whole coarse rollout (checkpointed): the loss is the error we report.
        optimiser.zero_grad()
        predicted = torchsph.rollout(coarse, scene.state, frames, dt=dt, pairs_fn=pairs_fn, observe=observe,
                                     checkpoint_every=8).observations
        error = scene.domain.minimum_image((predicted - target).reshape(-1, 2))
        loss = error.square().sum(dim=1).mean() / scene.particle_spacing**2
        loss.backward()
        optimiser.step()
        schedule.step()
        history.append(rollout_error())
        if epoch % 5 == 0 or epoch == epochs:
            print(f"epoch {epoch:3d}: rollout RMS error {history[-1]:.4e} dx")
    print(f"rollout error {history[0]:.3e} -> {history[-1]:.3e} dx ({history[-1] / history[0]:.1%} of the start)")
    from torchsph.io.plots import plot_curves

    plot_curves([("corrected coarse solver", range(len(history)), history, "o-")], args.plot,
                xlabel="epoch", ylabel="rollout RMS position error [dx]",
                title="Solver in the loop: coarse symplectic Euler against fine RK4", logy=True)
    print(f"plot: {args.plot}")


if __name__ == "__main__":
    main()
