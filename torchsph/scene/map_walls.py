"""Scene walls as density or volume maps instead of wall particles.

A scene config's ``walls`` field picks the model of its tank walls (``WallModel``): layers of
particles (Adami et al. 2012), a density map (Koschier & Bender 2017) or a volume map (Bender et
al. 2019). The map of a tank is built once for the scene's kernel, ``h`` and a grid spacing of
``MAP_SPACING_RATIO dx`` and cached on disk (``map_cache_dir``).

References:
    Koschier & Bender (2017), Density maps for improved SPH boundary handling, Proc. ACM
    SIGGRAPH/Eurographics SCA, doi:10.1145/3099564.3099565.
    Bender, Kugelstadt, Weiler & Koschier (2019), Volume maps: an implicit boundary representation
    for SPH, Proc. ACM SIGGRAPH Conf. Motion, Interaction and Games, doi:10.1145/3359566.3360077.
    Adami, Hu & Adams (2012), J. Comput. Phys. 231:7057, doi:10.1016/j.jcp.2012.05.005.
"""

from __future__ import annotations

import enum
import os
from pathlib import Path

from torchsph.boundary.maps import MapKind, build_map
from torchsph.boundary.sdf import HalfSpace, SignedDistance, Union
from torchsph.eisph.config import WallSlip
from torchsph.eisph.map_boundaries import MapBoundary
from torchsph.sph.kernels import Kernel

__all__ = ["WallModel", "MAP_SPACING_RATIO", "MAP_CLEARANCE_RATIO", "map_cache_dir", "open_tank",
           "tank_map_bounds", "map_boundary"]

#: Map grid spacing / dx. At dx / 2 the cubic interpolant's error of the boundary density of a flat
#: wall is below the lattice's own 2 % near-wall error (measured in tests/eisph/test_map_boundaries.py).
MAP_SPACING_RATIO = 0.5
#: Anti-penetration clearance / dx: SPlisHSPlasH projects at phi <= 0.1 r_p = 0.05 dx; the first lattice
#: layer sits at 0.5 dx, so this never touches a particle that a wall force holds.
MAP_CLEARANCE_RATIO = 0.05

_CACHE_ENV = "TORCHSPH_MAP_CACHE"


class WallModel(str, enum.Enum):
    """How a scene's walls are represented."""

    PARTICLES = "particles"  #: layers of wall particles (Adami et al. 2012)
    DENSITY_MAP = "density-map"  #: a density map (Koschier & Bender 2017)
    VOLUME_MAP = "volume-map"  #: a volume map (Bender et al. 2019)

    @property
    def map_kind(self) -> MapKind | None:
        return {WallModel.DENSITY_MAP: MapKind.DENSITY, WallModel.VOLUME_MAP: MapKind.VOLUME}.get(self)


def map_cache_dir() -> Path | None:
    """Folder of cached maps: ``$TORCHSPH_MAP_CACHE`` (empty: no cache), default ``~/.cache/torchsph/maps``."""
    value = os.environ.get(_CACHE_ENV)
    if value is None:
        return Path("~/.cache/torchsph/maps").expanduser()
    return Path(value).expanduser() if value.strip() else None


def open_tank(length: float, dim: int = 2) -> SignedDistance:
    """An open tank ``0 <= x <= length`` over a floor at ``y = 0`` (solid outside), as a union of half-spaces.

    ``phi`` is the exact distance to the nearest wall in the fluid. The walls have no top: the map's
    bounds end them, as the particle walls end at the wall height.
    """
    if dim != 2:
        raise ValueError(f"open_tank is 2D, got dim = {dim}")
    return Union((HalfSpace((0.0, 0.0), (0.0, 1.0)), HalfSpace((0.0, 0.0), (1.0, 0.0)),
                  HalfSpace((length, 0.0), (-1.0, 0.0))))


def tank_map_bounds(length: float, wall_height: float, kernel: Kernel, spacing: float
                    ) -> tuple[tuple[float, float], tuple[float, float]]:
    """Map bounds of ``open_tank(length)`` with walls up to ``wall_height`` [m]: the fluid region plus the
    map's band below the floor and beyond the side walls (``x`` in ``[-e, length + e]``, ``y`` in
    ``[-e, wall_height]``, ``e`` = support + stencil reach + dx)."""
    e = kernel.support_radius + 2.0 * MAP_SPACING_RATIO * spacing * kernel.dim ** 0.5 + spacing
    return (-e, -e), (length + e, wall_height)


def map_boundary(shape: SignedDistance, kernel: Kernel, model: WallModel, *, spacing: float,
                 bounds: tuple[tuple[float, ...], tuple[float, ...]], slip: WallSlip = WallSlip.NO_SLIP,
                 ) -> MapBoundary:
    """The ``MapBoundary`` of ``shape`` for a map wall model; the map is built or loaded from the cache.

    Args:
        shape: the boundary (positive in the fluid).
        kernel: the scene's kernel.
        model: ``WallModel.DENSITY_MAP`` or ``WallModel.VOLUME_MAP``.
        spacing: the particle spacing dx [m]; the map grid is ``MAP_SPACING_RATIO dx``.
        bounds: ``(lower, upper)`` [m] the map covers (see ``tank_map_bounds``).
        slip: the viscous wall condition.
    """
    model = WallModel(model)
    if model.map_kind is None:
        raise ValueError(f"map_boundary needs a map wall model, got {model.value!r}")
    wall_map = build_map(shape, kernel, kind=model.map_kind, spacing=MAP_SPACING_RATIO * spacing, bounds=bounds,
                         cache_dir=map_cache_dir())
    return MapBoundary(wall_map, slip=slip, clearance=MAP_CLEARANCE_RATIO * spacing)
