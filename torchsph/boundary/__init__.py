"""Boundary geometry (signed distances) and boundary maps (density and volume maps).

``sdf``: shapes with ``phi > 0`` in the fluid. ``maps``: precomputed boundary integrals on a
narrow-band grid, interpolated at particle positions (Koschier & Bender 2017; Bender et al. 2019).
"""

from torchsph.boundary.maps import (
    SampledMap,
    Interpolation,
    MapGrid,
    MapKind,
    MapSample,
    boundary_density,
    boundary_values_by_quadrature,
    boundary_values_by_trilinear_cells,
    build_map,
    closest_surface_point,
    map_key,
    solid_indicator,
    support_quadrature,
    trilinear_cell_integral,
)
from torchsph.boundary.sdf import (
    Box,
    Capsule,
    Circle,
    HalfSpace,
    Polygon2D,
    Posed,
    RigidMotion,
    SignedDistance,
    Sphere,
    TriangleMesh3D,
    Union,
    point_segment_distance,
    point_triangle_distance,
    rotation_matrix_2d,
    rotation_matrix_3d,
)

__all__ = [
    "SignedDistance", "HalfSpace", "Box", "Circle", "Sphere", "Capsule", "Polygon2D", "TriangleMesh3D",
    "Union", "Posed", "RigidMotion", "rotation_matrix_2d", "rotation_matrix_3d", "point_segment_distance",
    "point_triangle_distance",
    "MapKind", "Interpolation", "MapGrid", "SampledMap", "MapSample", "build_map", "map_key",
    "support_quadrature", "solid_indicator", "boundary_values_by_quadrature",
    "boundary_values_by_trilinear_cells", "trilinear_cell_integral", "boundary_density",
    "closest_surface_point",
]
