"""Neighbour search: the domain, cell-hash pairs, and Verlet lists with a skin.

One concept per module: ``domain`` (the box and the one minimum image), ``distance`` (pair
distances), ``cells`` (the cell index the search sorts by), ``candidates`` (stencil windows,
expansion and the distance filter), ``pairs`` (``NeighbourPairs`` and ``find_pairs``), ``csr`` (the
receivers' row pointer), ``verlet`` (lists with a skin), ``brute_force`` (the O(N^2) reference).
"""

from torchsph.neighbours.brute_force import brute_force_pairs
from torchsph.neighbours.cells import default_rows_per_cutoff
from torchsph.neighbours.csr import PairIndexCache, receiver_row_pointer, row_pointer_dtype
from torchsph.neighbours.distance import (distance_sq_threshold, pair_distance, rowwise_dot, safe_sqrt,
                                          squared_pair_distance)
from torchsph.neighbours.domain import Domain
from torchsph.neighbours.pairs import NeighbourPairs, cell_order, find_pairs
from torchsph.neighbours.verlet import VerletList, build_verlet_list

__all__ = ["Domain", "NeighbourPairs", "find_pairs", "cell_order", "default_rows_per_cutoff", "pair_distance",
           "squared_pair_distance", "safe_sqrt", "rowwise_dot", "distance_sq_threshold", "PairIndexCache",
           "receiver_row_pointer", "row_pointer_dtype", "brute_force_pairs", "VerletList", "build_verlet_list"]
