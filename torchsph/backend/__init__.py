"""Hardware-specific fast paths, fenced: the one place where torchsph departs from plain torch.

Everything below ``torchsph.neighbours`` and ``torchsph.sph`` that is there for speed on the CPU
lives here: complex-number packing of 2D rows, numpy views of tensors, per-thread split gathers and
huge-page buffers (``cpu``), CSR products with shortcuts past ``autograd.Function.apply`` and their
``torch.compile`` operators (``csr``), the autograd test that uses a private functorch call
(``autograd``), the process-wide ``mallopt`` (``memory``) and ``torch._dynamo`` (``compile``).

Every fast path has a plain-torch reference (``reference``) that runs on any device: tensors not on
the CPU always take it, and ``TORCHSPH_REFERENCE=1`` or ``reference_path()`` force it (``switch``).
Physics code calls the primitives by name (``gather_rows``, ``scaled_rows``, ``where_rows``, ...);
which path ran never changes a value (bitwise, for finite inputs), except the CSR sums, which equal
``index_add`` to rounding.
"""

from torchsph.backend.autograd import tracks_derivatives
from torchsph.backend.compile import mark_dynamic
from torchsph.backend.csr import (PairIndexCache, receiver_sum, row_pointer_dtype, weighted_sender_matrix,
                                  weighted_sender_sum)
from torchsph.backend.memory import retain_freed_memory
from torchsph.backend.primitives import (complex_rows, empty_bytes, gather_rows, gather_values, indices_at_most,
                                         is_ascending, repeated_values, safe_sqrt, scaled_rows,
                                         sorted_insertion_points, total_and_max, true_indices, untraced, where_rows)
from torchsph.backend.switch import REFERENCE_VARIABLE, fast_paths, fast_paths_enabled, reference_path, use_fast_paths

__all__ = ["REFERENCE_VARIABLE", "fast_paths", "fast_paths_enabled", "reference_path", "use_fast_paths",
           "gather_rows", "gather_values", "scaled_rows", "where_rows", "true_indices", "indices_at_most",
           "is_ascending", "total_and_max", "empty_bytes", "complex_rows", "safe_sqrt", "untraced", "repeated_values",
           "sorted_insertion_points",
           "tracks_derivatives", "PairIndexCache", "row_pointer_dtype", "receiver_sum", "weighted_sender_sum",
           "weighted_sender_matrix",
           "retain_freed_memory", "mark_dynamic"]
