"""The case registry: one table, one file per case, and a case defined here alone that ``torchsph.run`` runs."""

from __future__ import annotations

import ast
import dataclasses
import importlib
import math
import pkgutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar, Sequence

import pytest
import torch

import torchsph
import torchsph.cases
from torchsph.cases import CASES, Case, build_scene, case_of, default_config, register, unregister
from torchsph.eisph.config import EISPHConfig
from torchsph.trajectory import Frame
from torchsph.scene.assemble import assemble_state
from torchsph.scene.sampling import lattice_block
from torchsph.scene.scene import Scene, SolverSettings

PACKAGE = Path(torchsph.__file__).parent

# ------------------------------------------------------------------------------ a case of this file alone


@dataclass(frozen=True)
class DropConfig:
    """A square of water falling freely under gravity (no walls): its centre of mass must follow g t^2 / 2.

    Attributes:
        resolution: particles per side. side: edge length [m]. gravity: g [m/s^2] along -y. t_end: [s].
    """

    SCENE: ClassVar[str] = "test-free-fall"

    resolution: int = 8
    side: float = 0.1
    gravity: float = 9.81
    t_end: float = 0.05
    solver: SolverSettings = field(default_factory=lambda: SolverSettings(integrator="symplectic-euler"))


def build_drop(cfg: DropConfig, *, device: torch.device | str | None = None,
               dtype: torch.dtype | None = None) -> Scene:
    dtype = dtype if dtype is not None else cfg.solver.torch_dtype
    dx = cfg.side / cfg.resolution
    fluid = lattice_block([0.0, 0.0], [cfg.side, cfg.side], dx, dtype=dtype, device=device)
    state = assemble_state(fluid, [], rest_density=1000.0, spacing=dx)
    speed = math.sqrt(2.0 * cfg.gravity * cfg.side)
    return Scene(DropConfig.SCENE, cfg, state, None, None, dx, speed, cfg.gravity, cfg.t_end, cfg.solver,
                 EISPHConfig(rest_density=1000.0, viscosity=1e-6), body_force=(0.0, -cfg.gravity))


def drop_metrics(scene: Scene, frames: Sequence[Frame]) -> dict:
    """The fall of the centre of mass [m] and the mean vertical velocity [m/s] at the last frame."""
    first, last = frames[0], frames[-1]
    return {"fall": float(first.position[:, 1].mean() - last.position[:, 1].mean()),
            "mean_vy": float(last.velocity[:, 1].mean()), "time": last.time}


DROP = Case(DropConfig.SCENE, DropConfig, build_drop, metrics=drop_metrics)


@pytest.fixture
def drop_case():
    register(DROP)  # the one line that makes it a case
    try:
        yield DROP
    finally:
        unregister(DROP.name)
    assert DROP.name not in CASES


def test_a_case_defined_in_a_test_file_runs_through_torchsph_run(drop_case):
    """No wall and no other force: the pairwise pressure and viscous forces cancel in the sum, so the
    mean velocity is -g t to rounding, and the fluid falls as g t^2 / 2. Symplectic Euler moves with
    the updated velocity, so its fall is g/2 sum(dt_k^2) longer than g t^2 / 2, at most g t dt_max / 2."""
    cfg = DropConfig()
    result = torchsph.run(cfg, max_steps=200)
    s = result.summary
    m = s["metrics"]
    t, g = m["time"], cfg.gravity
    assert s["scene"] == DROP.name and s["steps"] > 10 and t > 0.5 * cfg.t_end
    assert m["mean_vy"] == pytest.approx(-g * t, rel=1e-9)
    free_fall = 0.5 * g * t * t
    assert 0.0 <= m["fall"] - free_fall <= 0.5 * g * t * s["max_dt_s"] * (1 + 1e-9)
    assert result.scene.config == cfg


def test_an_unregistered_config_is_not_a_scene():
    with pytest.raises(ValueError, match="not a scene config: DropConfig"):
        build_scene(DropConfig())
    with pytest.raises(ValueError, match="not a scene config"):
        torchsph.run(DropConfig(), max_steps=1)


def test_a_name_registers_once(drop_case):
    with pytest.raises(ValueError, match="registered already"):
        register(DROP)
    with pytest.raises(ValueError, match="built-in"):
        unregister("dam-break")


# ------------------------------------------------------------------------------ the table


def _case_modules() -> list[str]:
    return sorted(m.name for m in pkgutil.iter_modules(torchsph.cases.__path__)
                  if not m.name.startswith("_") and m.name not in ("case", "reference"))


def test_every_case_file_is_in_the_table_once():
    modules = _case_modules()
    cases = [importlib.import_module(f"torchsph.cases.{name}").CASE for name in modules]
    assert sorted(c.name for c in cases) == sorted(CASES)
    for case in cases:
        assert CASES[case.name] is case
        assert case.config.SCENE == case.name
        assert isinstance(default_config(case.name), case.config)
        assert case_of(case.config()) is case


def test_scenes_and_default_config_come_from_the_table():
    assert list(torchsph.SCENES) == list(CASES)
    for name, (cls, build) in torchsph.SCENES.items():
        assert cls is CASES[name].config and build is CASES[name].build


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text())
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module:
            out.add(node.module)
        elif isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
    return out


def test_the_scene_layer_imports_no_solver_and_no_case():
    for path in (PACKAGE / "scene").glob("*.py"):
        for module in _imports(path):
            assert not module.startswith(("torchsph.eisph.step", "torchsph.integrate", "torchsph.io",
                                          "torchsph.cases", "torchsph.datasets", "torchsph.api")), (path, module)


def test_no_case_dispatch_outside_the_case_files():
    """No module outside ``torchsph/cases`` names a case's config class (``isinstance`` dispatch)."""
    names = [case.config.__name__ for case in CASES.values()]
    for path in PACKAGE.rglob("*.py"):
        if path.parent.name == "cases":
            continue
        text = path.read_text()
        for name in names:
            assert name not in text.replace(f"torchsph.cases.custom.{name}", ""), (path, name)


# ------------------------------------------------------------------------------ device and dtype


def _small(name: str) -> object:
    cfg = default_config(name)
    for key, value in (("resolution", 8), ("particle_spacing", 0.125), ("spacing", 0.05)):
        if any(f.name == key for f in dataclasses.fields(cfg)):
            cfg = dataclasses.replace(cfg, **{key: value})
    if name == "lid-driven-cavity-3d":
        cfg = dataclasses.replace(cfg, depth=0.75)  # periodic: more than twice the search reach
    return cfg


@pytest.mark.parametrize("name", [n for n in CASES if n != "custom"] + ["custom"])
def test_builders_follow_device_and_dtype(name):
    cfg = _small(name)
    default = build_scene(cfg)
    assert default.state.position.dtype == cfg.solver.torch_dtype
    scene = build_scene(cfg, device="cpu", dtype=torch.float32)
    state = scene.state
    for tensor in (state.position, state.velocity, state.pressure, state.density, state.mass):
        assert tensor.dtype == torch.float32 and tensor.device.type == "cpu"
    assert state.kind.dtype == torch.int64
    assert torch.equal(state.kind, default.state.kind)
    assert torch.allclose(state.position.double(), default.state.position, rtol=1e-6, atol=1e-6)
