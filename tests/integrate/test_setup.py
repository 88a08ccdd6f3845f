"""``build_step``: the one place a scene becomes its ``EISPHStep``."""

from __future__ import annotations

import dataclasses

import torch

from torchsph.cases import build_scene
from torchsph.cases.hydrostatic import HydrostaticConfig
from torchsph.cases.reverse_poiseuille import ReversePoiseuilleConfig
from torchsph.eisph.config import ViscosityForm
from torchsph.integrate.setup import build_step, step_config
from torchsph.scene.map_walls import MAP_CLEARANCE_RATIO
from torchsph.scene.scene import SolverSettings


def test_the_step_has_the_scene_kernel_physics_and_solver_choices():
    solver = SolverSettings(kernel="cubic_spline", smoothing_length_ratio=1.5, viscosity_form="morris",
                            artificial_viscosity=0.25, pressure_sweeps=2, wall_contact=0.5)
    scene = build_scene(HydrostaticConfig(resolution=8, solver=solver))
    step = build_step(scene)
    assert step.config.wall_contact_distance == 0.5 * scene.particle_spacing
    assert type(step.kernel).__name__ == "CubicSpline"
    assert step.kernel.smoothing_length == 1.5 * scene.particle_spacing
    assert step.config == step_config(scene.physics, solver, scene.particle_spacing)
    assert step.config.viscosity_form is ViscosityForm.MORRIS
    assert step.config.artificial_viscosity == 0.25 and step.config.pressure_sweeps == 2
    assert step.config.rest_density == scene.physics.rest_density and step.config.viscosity == scene.physics.viscosity
    position = scene.state.position
    assert torch.equal(step.body_force(position), torch.tensor([0.0, -9.81], dtype=position.dtype).expand_as(position))
    assert step.map_boundaries is None


def test_a_position_dependent_body_force_reaches_the_step():
    scene = build_scene(ReversePoiseuilleConfig(particle_spacing=0.125))
    step = build_step(scene)
    x = scene.state.position
    assert torch.equal(step.body_force(x)[:, 0], torch.where(x[:, 1] > 1.0, -1.0, 1.0).to(x.dtype))


def test_each_map_wall_becomes_a_map_boundary(tmp_path, monkeypatch):
    monkeypatch.setenv("TORCHSPH_MAP_CACHE", str(tmp_path))
    scene = build_scene(HydrostaticConfig(resolution=6, walls="density-map"))
    step = build_step(scene)
    (boundary,) = step.boundaries
    assert boundary.kind.value == "density"
    assert boundary.clearance == MAP_CLEARANCE_RATIO * scene.particle_spacing
    assert boundary.map.smoothing_length == step.kernel.smoothing_length
    again = build_step(dataclasses.replace(scene))  # loaded from the cache: the same map
    assert torch.equal(again.boundaries[0].map.values, boundary.map.values)
