"""The general scene: a whole case (domain, fluid blocks, walls, physics) described without code.

A ``CustomSceneConfig`` is what a scene file with ``scene = "custom"`` holds (``torchsph.scene.files``
reads and writes it; this module knows no file format). Everything is SI.

Sampling. Every particle sits on one lattice, the cell centres ``domain.lower + (i + 1/2) dx`` (``i``
any integer, so the lattice runs on past the domain into the walls):

* a fluid block takes the lattice points inside its shape (``phi >= 0``, ``phi`` the signed distance of
  ``torchsph.boundary.sdf`` positive in the fluid); where blocks overlap a point belongs to the first
  block that holds it;
* a wall takes the lattice points of its solid within ``layers`` spacings of the solid's surface
  (``-layers dx < phi <= 0``; a tank is a hollow box whose solid is exactly those layers, square
  corners included, as ``wall_layers_around``); where walls overlap the first one takes the point;
* fluid points inside any wall's solid are removed, so fluid never starts inside a wall.

A box face on a cell face of the lattice (``domain.lower + k dx``) is represented exactly; any other
face rounds to the nearest cell face, since a point is in or out by its centre. The particle counts
are therefore the area (volume) over dx^d to within one lattice row per face.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import ClassVar, Sequence

import torch
from torch import Tensor

from torchsph.boundary.sdf import Box, Circle, Polygon2D, SignedDistance, Sphere
from torchsph.cases._common import build_dtype
from torchsph.cases.case import Case
from torchsph.checks import fail, require
from torchsph.eisph.config import EISPHConfig
from torchsph.neighbours.domain import Domain
from torchsph.particles.kinds import ParticleKind
from torchsph.scene.assemble import assemble_state
from torchsph.scene.geometry import polygon_defect
from torchsph.scene.sampling import jitter as jitter_positions
from torchsph.scene.sampling import MAX_LATTICE_POINTS, lattice_block
from torchsph.scene.scene import Scene, SolverSettings, WALL_CONTACT, wall_layer_count

__all__ = [
    "DomainSpec", "FluidBlock", "WallBlock", "OutputSettings", "CustomSceneConfig", "build_custom",
    "FLUID_SHAPES", "WALL_SHAPES", "CASE",
]

#: shapes a ``[[fluid]]`` block may take, and the keys each one needs
FLUID_SHAPES: dict[str, tuple[str, ...]] = {
    "box": ("lower", "upper"), "polygon": ("vertices",), "circle": ("center", "radius"),
    "sphere": ("center", "radius"),
}
#: shapes a ``[[wall]]`` may take, and the keys each one needs
WALL_SHAPES: dict[str, tuple[str, ...]] = {"tank": ("lower", "upper"), **FLUID_SHAPES}
_GEOMETRY_KEYS = ("lower", "upper", "vertices", "center", "radius")
#: 2D-only and 3D-only shapes
_SHAPE_DIMENSION = {"polygon": 2, "circle": 2, "sphere": 3}
#: relative tolerance of "on the lattice" and "inside the domain" tests
_TOL = 1e-9


def _tuples(obj: object, *names: str) -> None:
    """Lists given from Python become tuples: the configs are frozen, hashable and compare equal to loaded ones."""
    for name in names:
        value = getattr(obj, name)
        if isinstance(value, (list, tuple)):
            value = tuple(tuple(v) if isinstance(v, list) else v for v in value)
            object.__setattr__(obj, name, value)


def _finite(values: Sequence[float]) -> bool:
    return all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in values)


def _vector(value: object, key: str) -> None:
    require(isinstance(value, tuple) and len(value) > 0 and _finite(value), key, "a list of finite numbers", value)


def _check_geometry(block: object, key: str, shapes: dict[str, tuple[str, ...]]) -> None:
    """The shape name, its keys present, other shapes' keys absent, and their values valid."""
    shape = block.shape
    require(shape in shapes, f"{key}.shape", f"one of {', '.join(shapes)}", shape)
    needed = shapes[shape]
    for name in _GEOMETRY_KEYS:
        value = getattr(block, name)
        if name in needed and value is None:
            raise ValueError(f"{key}.{name} is required by shape {shape!r} (which takes {', '.join(needed)})")
        if name not in needed and value is not None:
            raise ValueError(f"{key}.{name} is not a key of shape {shape!r} (which takes {', '.join(needed)})")
    if "lower" in needed:
        _vector(block.lower, f"{key}.lower")
        _vector(block.upper, f"{key}.upper")
        require(len(block.upper) == len(block.lower), f"{key}.upper", f"{len(block.lower)} numbers, as lower",
                block.upper)
        require(all(b > a for a, b in zip(block.lower, block.upper)), f"{key}.upper",
                f"> lower = {list(block.lower)} on every axis", block.upper)
        require(all(math.isfinite(b - a) for a, b in zip(block.lower, block.upper)), f"{key}.upper",
                f"a finite distance from lower = {list(block.lower)}", block.upper)
    if shape == "polygon":
        verts = block.vertices
        require(isinstance(verts, tuple) and len(verts) >= 3, f"{key}.vertices", "a list of >= 3 points [x, y]",
                verts)
        for i, v in enumerate(verts):
            require(isinstance(v, tuple) and len(v) == 2 and _finite(v), f"{key}.vertices[{i}]",
                    "a point [x, y] of finite numbers", v)
        defect = polygon_defect(verts)
        if defect is not None:
            fail(f"{key}.vertices", f"a simple polygon ({defect})", [list(v) for v in verts])
    if "center" in needed:
        _vector(block.center, f"{key}.center")
        require(isinstance(block.radius, (int, float)) and math.isfinite(block.radius) and block.radius > 0,
                f"{key}.radius", "a finite value > 0 [m]", block.radius)


# --------------------------------------------------------------------------------------------- blocks


@dataclass(frozen=True)
class DomainSpec:
    """The box the fluid lives in, and which of its axes are periodic.

    Attributes:
        lower: ``[d]`` lower corner [m]; it also anchors the particle lattice (cell centres
            ``lower + (i + 1/2) dx``).
        upper: ``[d]`` upper corner [m], ``> lower`` on every axis. A periodic axis must be a whole
            number of spacings long.
        periodic: ``[d]`` per-axis flags; default all ``false``. On a closed (non-periodic) axis the box
            is the region the fluid must stay in (``Scene.bounds``): fluid leaving it stops the run.
            Walls may lie outside it; a tank around the box is the usual closure.
    """

    KEY: ClassVar[str] = "domain"

    lower: tuple[float, ...]
    upper: tuple[float, ...]
    periodic: tuple[bool, ...] | None = None

    def __post_init__(self) -> None:
        _tuples(self, "lower", "upper", "periodic")
        _vector(self.lower, "domain.lower")
        _vector(self.upper, "domain.upper")
        require(len(self.upper) == len(self.lower), "domain.upper", f"{len(self.lower)} numbers, as domain.lower",
                self.upper)
        require(all(b > a for a, b in zip(self.lower, self.upper)), "domain.upper",
                f"> domain.lower = {list(self.lower)} on every axis", self.upper)
        require(all(math.isfinite(b - a) for a, b in zip(self.lower, self.upper)), "domain.upper",
                f"a finite distance from domain.lower = {list(self.lower)}", self.upper)
        if self.periodic is None:  # filled in so that a written file says what was used
            object.__setattr__(self, "periodic", (False,) * len(self.lower))
        require(isinstance(self.periodic, tuple) and all(isinstance(p, bool) for p in self.periodic)
                and len(self.periodic) == len(self.lower), "domain.periodic",
                f"a list of {len(self.lower)} booleans (one per axis)", self.periodic)

    @property
    def size(self) -> tuple[float, ...]:
        """Edge lengths [m]."""
        return tuple(b - a for a, b in zip(self.lower, self.upper))


@dataclass(frozen=True)
class FluidBlock:
    """One block of fluid (a ``[[fluid]]`` entry).

    Attributes:
        shape: ``box`` (``lower``, ``upper``), ``polygon`` (2D ``vertices``), ``circle`` (2D) or
            ``sphere`` (3D) (``center``, ``radius``).
        lower, upper: ``[d]`` corners of a box [m].
        vertices: ``[M, 2]`` polygon vertices in order [m], ``M >= 3``: a simple polygon (distinct
            vertices, non-zero area, no two edges crossing or touching but neighbours at their vertex).
        center: ``[d]`` centre [m]. radius: [m], > 0.
        velocity: ``[d]`` initial velocity [m/s]; default at rest.
        hydrostatic: start at the hydrostatic pressure ``rho_0 |a| (top - height)`` of the body
            acceleration ``a = gravity + body_force`` (its components along the closed axes: a periodic
            axis carries no mean pressure gradient), ``top`` being the block's highest point against
            ``a``; ``false`` starts at p = 0 (fluid in free fall, a drop in the air).
        jitter: random displacement of each particle, uniform in ``[-jitter dx, jitter dx]`` per axis,
            in [0, 0.5) (a fraction of dx). A displaced particle that would leave its block or enter a
            wall keeps its lattice position.
        seed: seed of the jitter's random generator (the same seed gives the same particles).
    """

    KEY: ClassVar[str] = "fluid"

    shape: str
    lower: tuple[float, ...] | None = None
    upper: tuple[float, ...] | None = None
    vertices: tuple[tuple[float, ...], ...] | None = None
    center: tuple[float, ...] | None = None
    radius: float | None = None
    velocity: tuple[float, ...] | None = None
    hydrostatic: bool = True
    jitter: float = 0.0
    seed: int = 0

    def __post_init__(self) -> None:
        _tuples(self, "lower", "upper", "vertices", "center", "velocity")
        _check_geometry(self, self.KEY, FLUID_SHAPES)
        if self.velocity is not None:
            _vector(self.velocity, "fluid.velocity")
        require(0.0 <= self.jitter < 0.5, "fluid.jitter", "in [0, 0.5) (a fraction of the spacing)", self.jitter)
        require(isinstance(self.seed, int) and self.seed >= 0, "fluid.seed", "an integer >= 0", self.seed)

    def signed_distance(self) -> SignedDistance:
        """The block's shape, ``phi > 0`` inside it [m]."""
        return _shape(self, fluid_inside=True)

    def height_range(self, up: Sequence[float]) -> tuple[float, float]:
        """``(min, max)`` of ``x · up`` over the block [m] (``up`` a unit vector)."""
        return _height_range(self, up)


@dataclass(frozen=True)
class WallBlock:
    """One wall (a ``[[wall]]`` entry): a solid whose outer layers are sampled as wall particles.

    Attributes:
        shape: ``tank`` (a hollow box around ``[lower, upper]``: walls on every face, the top face of
            the last axis left open with ``open_top``), ``box`` (a solid block ``[lower, upper]``),
            ``polygon`` (2D ``vertices``), ``circle`` (2D) or ``sphere`` (3D) (``center``, ``radius``).
        lower, upper: ``[d]`` corners [m]: of the solid box, or of the region a tank holds.
        vertices: ``[M, 2]`` polygon vertices in order [m], ``M >= 3``, a simple polygon (as a fluid block's).
        center: ``[d]`` centre [m]. radius: [m], > 0.
        open_top: tank only: no wall on the upper face of the last axis (y in 2D, z in 3D); default
            ``true``.
        layers: thickness of the wall in particle layers, >= 1; default enough for the kernel support
            (``ceil(support / dx)``: 3 for Wendland C2 at h = 1.3 dx). A tank is that thick; a solid is
            sampled that deep below its surface (deeper particles would not be felt by the fluid).
        velocity: ``[d]`` rigid velocity [m/s] of a moving wall (``ParticleKind.MOVING_WALL``). As the
            lid of the cavity, its particles stay in place: the velocity enters the no-slip condition
            only (a belt sliding along itself).
    """

    KEY: ClassVar[str] = "wall"

    shape: str
    lower: tuple[float, ...] | None = None
    upper: tuple[float, ...] | None = None
    vertices: tuple[tuple[float, ...], ...] | None = None
    center: tuple[float, ...] | None = None
    radius: float | None = None
    open_top: bool | None = None
    layers: int | None = None
    velocity: tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        _tuples(self, "lower", "upper", "vertices", "center", "velocity")
        _check_geometry(self, self.KEY, WALL_SHAPES)
        if self.shape == "tank":
            if self.open_top is None:  # filled in so that a written file says what was used
                object.__setattr__(self, "open_top", True)
        elif self.open_top is not None:
            raise ValueError(f"wall.open_top is a key of shape 'tank' only, not of {self.shape!r}")
        require(self.layers is None or (isinstance(self.layers, int) and self.layers >= 1), "wall.layers",
                "an integer >= 1 or unset (enough for the kernel support)", self.layers)
        if self.velocity is not None:
            _vector(self.velocity, "wall.velocity")

    @property
    def moving(self) -> bool:
        """Whether the wall has a non-zero velocity."""
        return self.velocity is not None and any(v != 0.0 for v in self.velocity)

    def thickness(self, spacing: float, solver: SolverSettings) -> float:
        """The wall thickness [m]: ``layers dx``."""
        return (self.layers if self.layers is not None else wall_layer_count(solver)) * spacing

    def extent(self, spacing: float, solver: SolverSettings) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """``(lower, upper)`` [m] of the box holding the wall's particles."""
        if self.shape == "tank":
            t = self.thickness(spacing, solver)
            lo = tuple(v - t for v in self.lower)
            hi = tuple(v + t for v in self.upper)
            if self.open_top:
                hi = hi[:-1] + (self.upper[-1],)
            return lo, hi
        return _shape(self, fluid_inside=False).surface_bounds()

    def masks(self, position: Tensor, spacing: float, solver: SolverSettings) -> tuple[Tensor, Tensor]:
        """``(layer, solid)`` ``[N]`` bools at ``position [N, d]``: wall particles and inside the solid."""
        t = self.thickness(spacing, solver)
        if self.shape == "tank":
            # The solid is the shell between the box and the box grown by t on every side (not grown
            # at an open top): square corners, as wall_layers_around, where distances would round them.
            lo, hi = self.extent(spacing, solver)
            solid = (Box(lo, hi)(position) <= 0) & (Box(self.lower, self.upper)(position) >= 0)
            return solid, solid
        phi = _shape(self, fluid_inside=False)(position)
        solid = phi <= 0
        return solid & (phi > -t), solid


def _shape(block: FluidBlock | WallBlock, *, fluid_inside: bool) -> SignedDistance:
    if block.shape in ("box", "tank"):
        return Box(block.lower, block.upper, fluid_inside=fluid_inside)
    if block.shape == "polygon":
        return Polygon2D(block.vertices, fluid_inside=fluid_inside)
    cls = Circle if block.shape == "circle" else Sphere
    return cls(block.center, block.radius, fluid_inside=fluid_inside)


def _height_range(block: FluidBlock, up: Sequence[float]) -> tuple[float, float]:
    if block.shape == "box":
        lo = sum(min(n * a, n * b) for n, a, b in zip(up, block.lower, block.upper))
        hi = sum(max(n * a, n * b) for n, a, b in zip(up, block.lower, block.upper))
        return lo, hi
    if block.shape == "polygon":
        heights = [sum(n * x for n, x in zip(up, v)) for v in block.vertices]
        return min(heights), max(heights)
    mid = sum(n * c for n, c in zip(up, block.center))
    return mid - block.radius, mid + block.radius


@dataclass(frozen=True)
class OutputSettings:
    """What ``torchsph run FILE`` writes when its command line does not say.

    Attributes:
        frames: intervals between frames, >= 1: ``frames + 1`` frames, t = 0 included, evenly spaced over ``t_end``.
        path: the run file (HDF5), relative to the working directory; default ``runs/<file name>.h5``.
    """

    KEY: ClassVar[str] = "output"

    frames: int = 100
    path: str | None = field(default=None, metadata={"unset": "runs/<file name>.h5"})

    def __post_init__(self) -> None:
        require(isinstance(self.frames, int) and self.frames >= 1, "output.frames", "an integer >= 1", self.frames)
        require(self.path is None or (isinstance(self.path, str) and self.path.strip() != ""), "output.path",
                "a non-empty file path or unset", self.path)


# --------------------------------------------------------------------------------------------- config


def _default_fluid() -> tuple[FluidBlock, ...]:
    return (FluidBlock("box", lower=(0.0, 0.0), upper=(0.4, 0.6)),)


def _default_wall() -> tuple[WallBlock, ...]:
    return (WallBlock("tank", lower=(0.0, 0.0), upper=(1.6, 0.8), open_top=False),)


@dataclass(frozen=True)
class CustomSceneConfig:
    """A general scene: fluid blocks and walls in a domain (a scene file with ``scene = "custom"``).

    The default is a small dam break: a 0.4 m x 0.6 m water column in a closed 1.6 m x 0.8 m tank.

    Attributes:
        dimension: d, 2 or 3.
        spacing: particle spacing dx [m], > 0.
        domain: the fluid's box, its periodic axes, and the lattice anchor (``DomainSpec``).
        fluid: the fluid blocks (``FluidBlock``), at least one; each inside the domain.
        wall: the walls (``WallBlock``), possibly none.
        gravity: ``[d]`` gravitational acceleration [m/s^2]; default 9.81 along minus the last axis.
        body_force: ``[d]`` further body acceleration [m/s^2] (a pressure gradient driving a periodic
            channel, say); default none.
        rest_density: rho_0 [kg/m^3], > 0.
        viscosity: kinematic viscosity nu [m^2/s], >= 0.
        reference_speed: U_ref [m/s], > 0: caps the time step (dt <= C h / U_ref) and scales the
            blow-up check; default ``sqrt(2 |a| H)`` with ``a = gravity + body_force`` and H the fluid's
            extent along ``a``, or the largest initial fluid or wall speed if that is larger.
        t_end: end time [s], > 0.
        free_surface: whether the fluid has a free surface (held at p = 0); ``false`` for a box full of
            fluid or a periodic flow, where the mean pressure is held at ``background_pressure``.
        background_pressure: mean fluid pressure [Pa] without a free surface (also the initial level).
        shifting: Fickian particle shifting coefficient A (``EISPHConfig.shifting``), >= 0; needs
            ``free_surface = false``.
        solver: numerical settings (``SolverSettings``); artificial viscosity alpha = 0.1 by default,
            as the dam break.
        output: frames and run file of ``torchsph run`` (``OutputSettings``).
    """

    SCENE: ClassVar[str] = "custom"
    #: keys a custom scene file must give (the defaults of the others are a complete scene)
    FILE_REQUIRED: ClassVar[tuple[str, ...]] = ("dimension", "spacing", "domain", "fluid")
    FILE_REQUIRED_HELP: ClassVar[str] = "dimension, spacing, a [domain] table and at least one [[fluid]] block"

    dimension: int = 2
    spacing: float = 0.02
    domain: DomainSpec = field(default_factory=lambda: DomainSpec((0.0, 0.0), (1.6, 0.8)))
    fluid: tuple[FluidBlock, ...] = field(default_factory=_default_fluid)
    wall: tuple[WallBlock, ...] = field(default_factory=_default_wall)
    gravity: tuple[float, ...] | None = None
    # metadata "unset": what a written scene file says an unset key means
    body_force: tuple[float, ...] | None = field(default=None, metadata={"unset": "none"})
    rest_density: float = 1000.0
    viscosity: float = 1e-6
    reference_speed: float | None = field(default=None, metadata={"unset": "sqrt(2 |a| H)"})
    t_end: float = 1.0
    free_surface: bool = True
    background_pressure: float = 0.0
    shifting: float = 0.0
    solver: SolverSettings = field(default_factory=lambda: SolverSettings(artificial_viscosity=0.1,
                                                                          wall_contact=WALL_CONTACT))
    output: OutputSettings = field(default_factory=OutputSettings)

    def __post_init__(self) -> None:
        _tuples(self, "fluid", "wall", "gravity", "body_force")
        d = self.dimension
        require(d in (2, 3), "dimension", "2 or 3", d)
        require(isinstance(self.spacing, (int, float)) and math.isfinite(self.spacing) and self.spacing > 0,
                "spacing", "a finite value > 0 [m]", self.spacing)
        require(isinstance(self.domain, DomainSpec), "domain", "a DomainSpec", self.domain)
        require(len(self.domain.lower) == d, "domain.lower", f"{d} numbers (dimension = {d})", self.domain.lower)
        if self.gravity is None:  # filled in so that a written file says what was used
            object.__setattr__(self, "gravity", (0.0,) * (d - 1) + (-9.81,))
        _vector(self.gravity, "gravity")
        require(len(self.gravity) == d, "gravity", f"{d} numbers (dimension = {d})", self.gravity)
        if self.body_force is not None:
            _vector(self.body_force, "body_force")
            require(len(self.body_force) == d, "body_force", f"{d} numbers (dimension = {d})", self.body_force)
        require(self.rest_density > 0 and math.isfinite(self.rest_density), "rest_density",
                "a finite value > 0 [kg/m^3]", self.rest_density)
        require(self.viscosity >= 0 and math.isfinite(self.viscosity), "viscosity", "a finite value >= 0 [m^2/s]",
                self.viscosity)
        require(self.t_end > 0 and math.isfinite(self.t_end), "t_end", "a finite value > 0 [s]", self.t_end)
        require(self.shifting >= 0, "shifting", ">= 0", self.shifting)
        require(self.shifting == 0 or not self.free_surface, "shifting", "0 with free_surface = true (shifting "
                "without a surface correction spreads the surface)", self.shifting)
        self._check_domain()
        require(isinstance(self.fluid, tuple) and len(self.fluid) >= 1, "fluid", "at least one [[fluid]] block",
                self.fluid)
        for i, block in enumerate(self.fluid):
            self._check_block(block, f"fluid[{i}]", inside_domain=True)
        for i, wall in enumerate(self.wall):
            self._check_block(wall, f"wall[{i}]", inside_domain=False)
        if self.reference_speed is not None:
            require(self.reference_speed > 0 and math.isfinite(self.reference_speed), "reference_speed",
                    "a finite value > 0 [m/s] or unset", self.reference_speed)
        elif not self.derived_reference_speed > 0:
            raise ValueError("reference_speed must be set (a finite value > 0 [m/s]): there is no gravity, body "
                             "force or initial velocity to derive it from")

    def _check_domain(self) -> None:
        dx = self.spacing
        support = self.solver.support_ratio() * dx
        search = (1.0 + self.solver.skin_ratio) * support
        for axis, (length, periodic) in enumerate(zip(self.domain.size, self.domain.periodic)):
            if not periodic:
                continue
            cells = length / dx
            require(abs(cells - round(cells)) <= _TOL * max(1.0, cells), "domain.upper",
                    f"a whole number of spacings (dx = {dx!r} m) from domain.lower on periodic axis {axis}",
                    self.domain.upper)
            require(length >= 2.0 * search, "domain.upper", f"at least 2 (1 + skin_ratio) support = {2 * search:.6g} m "
                    f"from domain.lower on periodic axis {axis} (a unique minimum image)", self.domain.upper)

    def _check_block(self, block: object, key: str, *, inside_domain: bool) -> None:
        d = self.dimension
        kind = FluidBlock if inside_domain else WallBlock
        require(isinstance(block, kind), key, f"a {kind.__name__}", block)
        need_dim = _SHAPE_DIMENSION.get(block.shape)
        if need_dim is not None and need_dim != d:
            other = {"circle": "sphere", "sphere": "circle"}.get(block.shape, "a box")
            raise ValueError(f"{key}.shape {block.shape!r} is {need_dim}D but dimension = {d}; use {other}")
        for name in ("lower", "upper", "center", "velocity"):
            value = getattr(block, name)
            require(value is None or len(value) == d, f"{key}.{name}", f"{d} numbers (dimension = {d})", value)
        if not inside_domain:
            return
        lo, hi = self.domain.lower, self.domain.upper
        up = [0.0] * d
        for axis in range(d):
            up[axis] = 1.0
            a, b = block.height_range(up)
            up[axis] = 0.0
            tol = _TOL * max(1.0, abs(lo[axis]), abs(hi[axis]))
            if a < lo[axis] - tol or b > hi[axis] + tol:
                raise ValueError(f"{key} must lie inside the domain (domain.lower = {list(lo)}, domain.upper = "
                                 f"{list(hi)}); on axis {axis} it spans [{a!r}, {b!r}]")

    # ----------------------------------------------------------------------------------------- derived

    @property
    def body_acceleration(self) -> tuple[float, ...]:
        """``gravity + body_force`` [m/s^2]."""
        f = self.body_force if self.body_force is not None else (0.0,) * self.dimension
        return tuple(g + b for g, b in zip(self.gravity, f))

    @property
    def derived_reference_speed(self) -> float:
        """The default U_ref [m/s]: ``sqrt(2 |a| H)``, or a larger initial fluid or wall speed."""
        a = self.body_acceleration
        magnitude = math.sqrt(sum(v * v for v in a))
        speed = 0.0
        if magnitude > 0:
            down = [v / magnitude for v in a]
            ranges = [block.height_range(down) for block in self.fluid]
            height = max(r[1] for r in ranges) - min(r[0] for r in ranges)
            speed = math.sqrt(2.0 * magnitude * height)
        for v in [b.velocity for b in self.fluid] + [w.velocity for w in self.wall]:
            if v is not None:
                speed = max(speed, math.sqrt(sum(c * c for c in v)))
        return speed


# --------------------------------------------------------------------------------------------- build


def _scene_lattice(cfg: CustomSceneConfig, dtype: torch.dtype, device: torch.device | str | None) -> Tensor:
    """Lattice points ``[M, d]`` [m] covering the domain and every wall (just the domain on periodic axes)."""
    dx = cfg.spacing
    anchor = cfg.domain.lower
    lower, upper = list(cfg.domain.lower), list(cfg.domain.upper)
    for wall in cfg.wall:
        lo, hi = wall.extent(dx, cfg.solver)
        lower = [min(a, b) for a, b in zip(lower, lo)]
        upper = [max(a, b) for a, b in zip(upper, hi)]
    lo_cells, hi_cells = [], []
    for axis in range(cfg.dimension):
        if cfg.domain.periodic[axis]:  # exactly the periodic length: walls beyond it are cut there
            lo_cells.append(0)
            hi_cells.append(int(round(cfg.domain.size[axis] / dx)))
        else:  # outwards to whole cells of the lattice anchored at domain.lower
            lo_cells.append(math.floor((lower[axis] - anchor[axis]) / dx + _TOL))
            hi_cells.append(math.ceil((upper[axis] - anchor[axis]) / dx - _TOL))
    count = math.prod(b - a for a, b in zip(lo_cells, hi_cells))
    if count > MAX_LATTICE_POINTS:
        raise ValueError(f"spacing must be larger: the domain and walls span {count} lattice points at "
                         f"dx = {dx!r} m (at most {MAX_LATTICE_POINTS})")
    # In index space first (i + 1/2 is exact), then anchor + (i + 1/2) dx: points inside the domain are
    # then the very floats lattice_block(domain.lower, ..., dx) gives, as in the built-in scenes.
    cells = lattice_block(lo_cells, hi_cells, 1.0, dtype=dtype, device=device)
    return torch.tensor(anchor, dtype=dtype, device=device) + cells * dx


def build_custom(cfg: CustomSceneConfig, *, device: torch.device | str | None = None,
                 dtype: torch.dtype | None = None) -> Scene:
    """The scene a ``CustomSceneConfig`` describes (see the module docstring for the sampling rules)."""
    dtype = build_dtype(cfg, dtype)
    dx, d = cfg.spacing, cfg.dimension
    lattice = _scene_lattice(cfg, dtype, device)
    device = lattice.device

    # Walls first: fluid is then taken only outside every solid.
    wall_owner = torch.full((lattice.shape[0],), -1, dtype=torch.int64, device=device)
    in_solid = torch.zeros(lattice.shape[0], dtype=torch.bool, device=device)
    for i, wall in enumerate(cfg.wall):
        layer, solid = wall.masks(lattice, dx, cfg.solver)
        wall_owner[layer & (wall_owner < 0)] = i
        in_solid |= solid
        if not bool((wall_owner == i).any()):
            raise ValueError(f"wall[{i}] holds no lattice point at spacing = {dx!r} m (thinner than the spacing, "
                             "or wholly under earlier walls or beyond a periodic axis)")

    fluid_owner = torch.full((lattice.shape[0],), -1, dtype=torch.int64, device=device)
    for i, block in enumerate(cfg.fluid):
        inside = block.signed_distance()(lattice) >= 0
        fluid_owner[inside & ~in_solid & (fluid_owner < 0)] = i
        if not bool((fluid_owner == i).any()):
            raise ValueError(f"fluid[{i}] holds no lattice point at spacing = {dx!r} m (smaller than the spacing, "
                             "inside a wall, or wholly under earlier blocks)")

    is_fluid = fluid_owner >= 0
    fluid = lattice[is_fluid]
    owner = fluid_owner[is_fluid]
    velocity = torch.zeros_like(fluid)
    pressure = torch.full((fluid.shape[0],), 0.0 if cfg.free_surface else cfg.background_pressure, dtype=dtype,
                          device=device)
    # The hydrostatic balance only along closed axes: a periodic axis has no mean pressure gradient.
    a = [0.0 if periodic else v for v, periodic in zip(cfg.body_acceleration, cfg.domain.periodic)]
    magnitude = math.sqrt(sum(v * v for v in a))
    up = [-v / magnitude for v in a] if magnitude > 0 else None
    for i, block in enumerate(cfg.fluid):
        rows = owner == i
        if block.velocity is not None:
            velocity[rows] = torch.tensor(block.velocity, dtype=dtype, device=device)
        if block.hydrostatic and up is not None:
            top = block.height_range(up)[1]
            height = fluid[rows] @ torch.tensor(up, dtype=dtype, device=device)
            pressure[rows] += cfg.rest_density * magnitude * (top - height)
    for i, block in enumerate(cfg.fluid):
        if block.jitter > 0:
            fluid = _jitter_block(cfg, block, fluid, owner == i)

    walls = []
    for i, wall in enumerate(cfg.wall):
        kind = ParticleKind.MOVING_WALL if wall.moving else ParticleKind.WALL
        vel = wall.velocity if wall.velocity is not None else (0.0,) * d
        walls.append((lattice[wall_owner == i], kind, tuple(vel)))
    state = assemble_state(fluid, walls, rest_density=cfg.rest_density, spacing=dx, fluid_velocity=velocity,
                           fluid_pressure=pressure)

    eisph = EISPHConfig(rest_density=cfg.rest_density, viscosity=cfg.viscosity, free_surface=cfg.free_surface,
                        background_pressure=cfg.background_pressure, shifting=cfg.shifting)
    domain, bounds = _domain_and_bounds(cfg, lattice)
    reference_speed = cfg.reference_speed if cfg.reference_speed is not None else cfg.derived_reference_speed
    max_body = math.sqrt(sum(v * v for v in cfg.body_acceleration))
    return Scene("custom", cfg, state, domain, bounds, dx, reference_speed, max_body, cfg.t_end, cfg.solver, eisph,
                 body_force=cfg.body_acceleration)


def _jitter_block(cfg: CustomSceneConfig, block: FluidBlock, fluid: Tensor, rows: Tensor) -> Tensor:
    generator = torch.Generator().manual_seed(block.seed)
    moved = jitter_positions(fluid[rows], block.jitter * cfg.spacing, generator)
    keep = block.signed_distance()(moved) >= 0
    for wall in cfg.wall:
        keep &= ~wall.masks(moved, cfg.spacing, cfg.solver)[1]
    out = fluid.clone()
    out[rows] = torch.where(keep.unsqueeze(1), moved, fluid[rows])
    return out


def _domain_and_bounds(cfg: CustomSceneConfig, lattice: Tensor) -> tuple[Domain | None, tuple | None]:
    """The neighbour-search ``Domain`` (periodic axes) and the closed bounds the fluid must stay in."""
    periodic = cfg.domain.periodic
    if not any(periodic):  # a closed box: free-space search, as the built-in tanks
        return None, (tuple(cfg.domain.lower), tuple(cfg.domain.upper))
    # On closed axes the search box holds every particle, with a spacing to spare beyond the
    # half-spacing slack of the bounds check (a particle outside it is an error of the search).
    lo = lattice.amin(0).tolist()
    hi = lattice.amax(0).tolist()
    lower = tuple(cfg.domain.lower[k] if periodic[k] else min(lo[k], cfg.domain.lower[k]) - cfg.spacing
                  for k in range(cfg.dimension))
    upper = tuple(cfg.domain.upper[k] if periodic[k] else max(hi[k], cfg.domain.upper[k]) + cfg.spacing
                  for k in range(cfg.dimension))
    domain = Domain(lower, upper, periodic)
    if all(periodic):
        return domain, None
    bounds = (tuple(-math.inf if periodic[k] else cfg.domain.lower[k] for k in range(cfg.dimension)),
              tuple(math.inf if periodic[k] else cfg.domain.upper[k] for k in range(cfg.dimension)))
    return domain, bounds


CASE = Case("custom", CustomSceneConfig, build_custom)
