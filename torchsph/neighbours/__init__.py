"""Neighbour search: the domain, cell-hash pairs, and Verlet lists with a skin."""

from torchsph.neighbours.brute_force import brute_force_pairs
from torchsph.neighbours.domain import Domain
from torchsph.neighbours.pairs import NeighbourPairs, cell_order, default_rows_per_cutoff, find_pairs, pair_distance
from torchsph.neighbours.verlet import VerletList, build_verlet_list

__all__ = ["Domain", "NeighbourPairs", "find_pairs", "cell_order", "default_rows_per_cutoff", "pair_distance",
           "brute_force_pairs", "VerletList", "build_verlet_list"]
