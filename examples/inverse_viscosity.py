"""Fit the viscosity of a Taylor–Green vortex to a reference rollout by gradient descent.

    .venv/bin/python examples/inverse_viscosity.py                     # writes inverse_viscosity.png
    .venv/bin/python examples/inverse_viscosity.py --plot fit.png

The reference is a rollout at nu = 0.01 m^2/s (Re = 100); the model starts at twice that and learns
nu through a checkpointed rollout (``torchsph.rollout``) with ``PhysicalParameters``. The loss is
the mean squared position error over the rollout. The picture shows |nu / nu_true - 1| and the loss
per iteration.
"""

from __future__ import annotations

import argparse

import torch

import torchsph
from torchsph.cases.taylor_green import TaylorGreenConfig
from torchsph.integrate.setup import build_step
from torchsph.learning import rebuild_pairs


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--max-steps", type=int, default=None, help="optimisation iterations (default 40)")
    parser.add_argument("--plot", default="inverse_viscosity.png", help="PNG of nu and the loss per iteration")
    args = parser.parse_args()
    iterations = 40 if args.max_steps is None else args.max_steps
    scene = torchsph.build_scene(TaylorGreenConfig(resolution=10, shifting=0.0))
    true_viscosity = scene.config.viscosity
    pairs_fn = rebuild_pairs(scene.kernel.support_radius, domain=scene.domain)
    dt, steps = 5e-3, 8

    def positions(step: torch.nn.Module) -> torch.Tensor:
        return torchsph.rollout(step, scene.state, steps, dt=dt, pairs_fn=pairs_fn, observe=lambda s: s.position,
                                checkpoint_every=4).observations

    with torch.no_grad():
        target = positions(build_step(scene))
    # Learn log(nu) so the viscosity stays positive.
    log_nu = torch.nn.Parameter(torch.tensor(2.0 * true_viscosity, dtype=torch.float64).log())
    optimiser = torch.optim.Adam([log_nu], lr=0.1)
    schedule = torch.optim.lr_scheduler.ExponentialLR(optimiser, gamma=0.9)  # settle, don't orbit
    ratios, losses = [log_nu.exp().item() / true_viscosity], []  # nu / nu_true before each update
    for it in range(iterations):
        optimiser.zero_grad()
        model = build_step(scene).replace(physical_parameters=torchsph.PhysicalParameters(viscosity=log_nu.exp()))
        error = scene.domain.minimum_image((positions(model) - target).reshape(-1, 2))
        loss = error.square().sum(dim=1).mean() / scene.particle_spacing**2
        loss.backward()
        optimiser.step()
        schedule.step()
        losses.append(loss.item())
        ratios.append(log_nu.exp().item() / true_viscosity)
        if it % 5 == 0 or it == iterations - 1:
            print(f"iteration {it:3d}: loss {loss.item():.3e}, nu = {log_nu.exp().item():.5f} m^2/s "
                  f"(true {true_viscosity:.5f})")
    error = abs(log_nu.exp().item() / true_viscosity - 1)
    print(f"recovered nu = {log_nu.exp().item():.6f} m^2/s, {error:.2%} from the true {true_viscosity:g}")

    from torchsph.io import plot_curves

    plot_curves([("|nu / nu_true - 1|", range(len(ratios)), [abs(r - 1.0) for r in ratios], "o-"),
                 ("loss (mean squared position error / dx²)", range(len(losses)), losses, "s-")], args.plot,
                xlabel="iteration (nu before the update)", ylabel="relative error of nu; loss",
                title="Fitting the viscosity through a rollout", logy=True)
    print(f"plot: {args.plot}")


if __name__ == "__main__":
    main()
