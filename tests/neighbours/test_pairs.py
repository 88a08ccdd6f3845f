"""Tests for torchsph.neighbours.pairs: ``find_pairs`` against the O(N^2) reference, and its contract.

Every comparison checks the pair *set* (and the count, so duplicates show up) and then ``r_ij`` and
``dist`` against ``brute_force_pairs`` after sorting both lists by ``(receiver, sender)``.
"""

from __future__ import annotations

import itertools
import math
import time

import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from torchsph.neighbours import Domain, NeighbourPairs, brute_force_pairs, cell_order, find_pairs, pair_distance
import torchsph.neighbours.candidates as candidates_module
import torchsph.neighbours.cells as cells_module
from torchsph.neighbours.candidates import _pairs_in_rank_order
from torchsph.neighbours.cells import _row_index, default_rows_per_cutoff

F32, F64 = torch.float32, torch.float64
DTYPES = pytest.mark.parametrize("dtype", [F32, F64], ids=["f32", "f64"])
ROWS = pytest.mark.parametrize("rows_per_cutoff", [1, 2, 3])


# Every test runs with the windows read from the dense table of x-bins (chosen wherever it fits,
# so for most inputs here) and with the binary searches that serve sparse or huge domains. With the
# bins, the candidates are laid out in dense rows wherever the neighbour counts are even enough
# ("bins"), in dense rows wherever the table is padded, however uneven ("bins-dense-rows"), or as
# one flat list ("bins-flat"): all three must give the same pairs.
@pytest.fixture(autouse=True, params=["bins", "bins-dense-rows", "bins-flat", "search"])
def window_lookup(request, monkeypatch):
    if request.param == "search":
        monkeypatch.setattr(cells_module, "_MAX_BINS_PER_PARTICLE", 0)
        monkeypatch.setattr(cells_module, "_MIN_BINS", 0)
    elif request.param == "bins-dense-rows":
        monkeypatch.setattr(candidates_module, "_DENSE_SLOTS_PER_CANDIDATE", math.inf)
    elif request.param == "bins-flat":
        monkeypatch.setattr(candidates_module, "_DENSE_SLOTS_PER_CANDIDATE", 0.0)
    return request.param


# ----------------------------------------------------------------------------------------------
# helpers


def _gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _pair_set(p: NeighbourPairs) -> set[tuple[int, int]]:
    return set(zip(p.receiver.tolist(), p.sender.tolist()))


def _sorted(p: NeighbourPairs) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    n = max(p.num_particles, 1)
    perm = torch.argsort(p.receiver * n + p.sender, stable=True)
    return p.receiver[perm], p.sender[perm], p.r_ij[perm], p.dist[perm]


def check_invariants(p: NeighbourPairs, position: torch.Tensor, cutoff: float, domain: Domain | None) -> None:
    """The layout contract of ``NeighbourPairs`` that holds for every input."""
    n, d = position.shape
    e = p.num_pairs
    assert p.num_particles == n
    assert p.cutoff == float(cutoff)
    assert p.domain is domain
    assert p.receiver.dtype == torch.int64 and p.sender.dtype == torch.int64
    assert p.receiver.shape == (e,) and p.sender.shape == (e,)
    assert p.r_ij.shape == (e, d) and p.dist.shape == (e,)
    assert p.r_ij.dtype == position.dtype and p.dist.dtype == position.dtype
    assert p.r_ij.device == position.device and p.receiver.device == position.device
    if e == 0:
        return
    assert int(p.receiver.min()) >= 0 and int(p.receiver.max()) < n
    assert int(p.sender.min()) >= 0 and int(p.sender.max()) < n
    assert not bool((p.receiver == p.sender).any()), "self pairs"
    key = p.receiver * n + p.sender
    assert bool((key[1:] > key[:-1]).all()), "not strictly sorted by (receiver, sender)"
    # Symmetry: (j, i) is present for every (i, j), with r_ji == -r_ij exactly.
    rev = p.sender * n + p.receiver
    slot = torch.searchsorted(key, rev).clamp_(max=e - 1)
    assert bool((key[slot] == rev).all()), "missing mirrored pair"
    assert torch.equal(p.r_ij[slot], -p.r_ij)
    assert torch.equal(p.dist[slot], p.dist)
    assert bool((p.dist >= 0).all())


def assert_matches_brute_force(position: torch.Tensor, cutoff: float, domain: Domain | None = None,
                               rows_per_cutoff: int | None = None) -> NeighbourPairs:
    got = find_pairs(position, cutoff=cutoff, domain=domain, rows_per_cutoff=rows_per_cutoff)
    ref = brute_force_pairs(position, cutoff=cutoff, domain=domain)
    check_invariants(got, position, cutoff, domain)
    assert_same_pairs(got, ref)
    return got


def assert_same_pairs(got: NeighbourPairs, ref: NeighbourPairs) -> None:
    got_set, ref_set = _pair_set(got), _pair_set(ref)
    missing, extra = ref_set - got_set, got_set - ref_set
    assert not missing and not extra, (
        f"{len(missing)} missing (e.g. {sorted(missing)[:5]}), {len(extra)} extra (e.g. {sorted(extra)[:5]})"
    )
    assert got.num_pairs == ref.num_pairs, "duplicate pairs"
    gi, gj, gr, gd = _sorted(got)
    ri, rj, rr, rd = _sorted(ref)
    torch.testing.assert_close(gi, ri, rtol=0, atol=0)
    torch.testing.assert_close(gj, rj, rtol=0, atol=0)
    torch.testing.assert_close(gr, rr)
    torch.testing.assert_close(gd, rd)


def _lattice(counts: tuple[int, ...], spacing: float, lower: tuple[float, ...] | None = None,
             dtype: torch.dtype = F64) -> torch.Tensor:
    axes = [torch.arange(c, dtype=F64) * spacing for c in counts]
    grid = torch.stack(torch.meshgrid(*axes, indexing="ij"), dim=-1).reshape(-1, len(counts))
    if lower is not None:
        grid = grid + torch.tensor(lower, dtype=F64)
    return grid.to(dtype)


def _uniform(n: int, lower, upper, seed: int, dtype=F64) -> torch.Tensor:
    lo = torch.tensor(lower, dtype=F64)
    hi = torch.tensor(upper, dtype=F64)
    u = torch.rand(n, len(lower), generator=_gen(seed), dtype=F64)
    return (lo + u * (hi - lo)).to(dtype)


def _periodic_subsets(d: int) -> list[tuple[bool, ...]]:
    return list(itertools.product([False, True], repeat=d))


# ----------------------------------------------------------------------------------------------
# random clouds, every dimension and every periodic subset


@DTYPES
@pytest.mark.parametrize("d", [1, 2, 3])
def test_random_cloud_free_space(d, dtype):
    n = {1: 300, 2: 500, 3: 600}[d]
    x = _uniform(n, (-1.5,) * d, (2.5,) * d, seed=10 + d, dtype=dtype)
    for cutoff in (0.13, 0.4):
        p = assert_matches_brute_force(x, cutoff)
        assert p.num_pairs > 0


@DTYPES
@pytest.mark.parametrize("d", [1, 2, 3])
def test_random_cloud_all_periodic_subsets(d, dtype):
    lower = (-0.7, 0.3, 2.0)[:d]
    size = (3.1, 2.3, 1.9)[:d]
    upper = tuple(a + s for a, s in zip(lower, size))
    n = {1: 200, 2: 400, 3: 500}[d]
    x = _uniform(n, lower, upper, seed=20 + d, dtype=dtype)
    for periodic in _periodic_subsets(d):
        domain = Domain(lower, upper, periodic)
        for cutoff in (0.21, 0.55):
            assert_matches_brute_force(x, cutoff, domain)


@ROWS
@pytest.mark.parametrize("d", [2, 3])
def test_rows_per_cutoff(d, rows_per_cutoff):
    x = _uniform(400, (0.0,) * d, (2.0,) * d, seed=30 + d)
    assert_matches_brute_force(x, 0.3, None, rows_per_cutoff)
    assert_matches_brute_force(x, 0.3, Domain((0.0,) * d, (2.0,) * d, True), rows_per_cutoff)
    assert_matches_brute_force(x, 0.3, Domain((0.0,) * d, (2.0,) * d, (True,) + (False,) * (d - 1)),
                               rows_per_cutoff)


def test_rows_per_cutoff_invalid():
    with pytest.raises(ValueError, match="rows_per_cutoff"):
        find_pairs(torch.zeros(3, 2, dtype=F64), cutoff=1.0, rows_per_cutoff=4)


# ----------------------------------------------------------------------------------------------
# lattices: particles on row boundaries, pairs exactly at the cutoff


@DTYPES
@pytest.mark.parametrize("d", [1, 2, 3])
@pytest.mark.parametrize("spacing_per_cutoff", [0.5, 1.0, 0.5 * (1.0 + 1e-6)],
                         ids=["half", "one", "row-height"])
def test_lattice_on_cell_faces(d, dtype, spacing_per_cutoff):
    """Lattice points at integer multiples of ``cutoff / 2`` and ``cutoff``: they sit on row faces.

    ``0.5 * (1 + 1e-6)`` is the row height ``find_pairs`` uses, so points land exactly on its faces.
    """
    cutoff = 1.0
    spacing = spacing_per_cutoff * cutoff
    counts = {1: (40,), 2: (12, 11), 3: (7, 6, 6)}[d]
    x = _lattice(counts, spacing, dtype=dtype)
    p = assert_matches_brute_force(x, cutoff)
    # Pairs exactly at dist == cutoff are excluded: with spacing == cutoff, there are none at all.
    assert bool((p.dist < cutoff).all())
    if spacing_per_cutoff == 1.0:
        assert p.num_pairs == 0
    upper = tuple((c - 1) * spacing for c in counts)
    for periodic in _periodic_subsets(d):
        if any(p_ for p_ in periodic):
            # A periodic box holding the lattice: length = count * spacing.
            upper_p = tuple(c * spacing if per else u for c, u, per in zip(counts, upper, periodic))
            domain = Domain((0.0,) * d, upper_p, periodic)
        else:
            domain = Domain((0.0,) * d, upper, periodic)
        assert_matches_brute_force(x, cutoff, domain)


@DTYPES
@pytest.mark.parametrize("d", [2, 3])
def test_lattice_cutoff_equals_lattice_distance(d, dtype):
    """Cutoff exactly a (representable) lattice distance: those pairs are excluded, ``<`` not ``<=``."""
    x = _lattice((8,) * d, 0.5, lower=(-1.0,) * d, dtype=dtype)
    for cutoff, spacing_multiple in ((1.0, 2), (1.5, 3), (0.5, 1)):
        p = assert_matches_brute_force(x, cutoff)
        assert bool((p.dist < cutoff).all())
        # Number of lattice vectors strictly shorter than the cutoff, counted directly.
        m = spacing_multiple
        vecs = [v for v in itertools.product(range(-m, m + 1), repeat=d)
                if 0 < sum(c * c for c in v) < m * m]
        expected = sum(math.prod(8 - abs(c) for c in v) for v in vecs)
        assert p.num_pairs == expected


@DTYPES
@ROWS
def test_pairs_on_the_edge_of_level_narrowed_windows(dtype, rows_per_cutoff, window_lookup, monkeypatch):
    """3D windows narrowed to a particle's level inside its row (``_level_reaches``): receivers on
    level and row boundaries, senders in the neighbouring rows just inside and just outside the
    cutoff at the end of the chord the narrowed window must still hold."""
    if window_lookup != "search":
        monkeypatch.setattr(cells_module, "_MAX_BINS_PER_PARTICLE", 10**6)  # the dense, levelled table
    cutoff = 1.0
    domain = Domain((-2.0,) * 3, (30.0, 6.0, 6.0))
    height = cutoff / rows_per_cutoff * (1.0 + cells_module._WINDOW_SLACK)
    level = height / cells_module._ROW_LEVELS
    gen = _gen(17)
    receivers, senders = [], []
    for k in range(35):
        # On level boundaries of the rows (from the domain's lower corner), some on row faces.
        y, z = -2.0 + 3.0 * height + (k % 7) * level * 3, -2.0 + 3.0 * height + (k // 7) * level * 5
        for _ in range(6):
            dy, dz = (torch.rand(2, generator=gen, dtype=F64) * 2.0 - 1.0).tolist()
            dy, dz = dy * 0.95, dz * math.sqrt(max(0.95 ** 2 - dy * dy, 0.0))
            chord = math.sqrt(cutoff * cutoff - dy * dy - dz * dz)
            for dx in (chord * (1 - 1e-5), chord * (1 + 1e-5)):
                receivers.append((2.5 * (k % 10), y, z))
                senders.append((2.5 * (k % 10) + dx, y + dy, z + dz))
    x = torch.tensor(receivers + senders, dtype=dtype)
    if window_lookup != "search":
        assert _row_index(x, cutoff, domain, rows_per_cutoff).sorted_level is not None
    p = assert_matches_brute_force(x, cutoff, domain, rows_per_cutoff=rows_per_cutoff)
    assert p.num_pairs > 0


@pytest.mark.parametrize(
    "position, cutoff",
    [
        # float64: dist_sq = 5 < cutoff**2 = 5.000000000000001, but dist = sqrt(5) == cutoff.
        (torch.tensor([[0.0, 0.0], [1.0, 2.0]], dtype=F64), math.sqrt(5.0)),
        # float32: dist = 1.1542851925 < cutoff, but float32(cutoff) == dist.
        (torch.tensor([[0.0], [1.1542852463523583]], dtype=F32), 1.1542852463523583),
    ],
    ids=["f64-sqrt5", "f32-rounded-cutoff"],
)
def test_cutoff_predicate_matches_brute_force(position, cutoff):
    """Both searches should apply one predicate for pairs within rounding of the cutoff."""
    p = find_pairs(position, cutoff=cutoff)
    assert_same_pairs(p, brute_force_pairs(position, cutoff=cutoff))
    assert bool((p.dist < cutoff).all())


# ----------------------------------------------------------------------------------------------
# uneven distributions


@DTYPES
@pytest.mark.parametrize("d", [1, 2, 3])
def test_clustered_blob_and_sparse_cloud(d, dtype):
    """Most particles in one tiny blob, a few far away: very uneven candidate ranges."""
    g = _gen(40 + d)
    blob = 0.3 + 1e-3 * torch.rand(200, d, generator=g, dtype=F64)
    far = 500.0 * torch.rand(600, d, generator=g, dtype=F64) + 5.0
    x = torch.cat([far[:300], blob, far[300:]]).to(dtype)
    cutoff = 0.5
    for domain in (None, Domain((0.0,) * d, (600.0,) * d, False), Domain((0.0,) * d, (600.0,) * d, True)):
        p = assert_matches_brute_force(x, cutoff, domain)
        assert p.num_pairs >= 200 * 199


@DTYPES
@pytest.mark.parametrize("d", [1, 2, 3])
def test_coincident_particles(d, dtype):
    """Several particles at one point are mutual neighbours with ``dist == 0``."""
    g = _gen(50 + d)
    base = torch.rand(40, d, generator=g, dtype=F64) * 3.0
    point = torch.full((1, d), 1.25, dtype=F64)
    x = torch.cat([base[:20], point.expand(5, d), base[20:], point.expand(2, d)]).to(dtype)
    for domain in (None, Domain((0.0,) * d, (3.0,) * d, True)):
        p = assert_matches_brute_force(x, 0.4, domain)
        same = p.dist == 0
        idx = set(range(20, 25)) | {45, 46}
        zero_pairs = {(i, j) for i, j in zip(p.receiver[same].tolist(), p.sender[same].tolist())}
        assert {(i, j) for i in idx for j in idx if i != j} <= zero_pairs


def test_all_particles_coincident():
    x = torch.full((50, 3), -2.0, dtype=F64)
    p = assert_matches_brute_force(x, 0.1)
    assert p.num_pairs == 50 * 49
    assert bool((p.dist == 0).all())


def _chunked_reference(x: torch.Tensor, cutoff: float, domain: Domain | None) -> set[tuple[int, int]]:
    """All pairs ``< cutoff`` with O(chunk * N) memory (for the sparse test)."""
    out = set()
    n = x.shape[0]
    for start in range(0, n, 256):
        xi = x[start:start + 256]
        r = xi[:, None, :] - x[None, :, :]
        if domain is not None:
            r = domain.minimum_image(r.reshape(-1, x.shape[1])).reshape(r.shape)
        dist = pair_distance(r)
        i, j = (dist < cutoff).nonzero(as_tuple=True)
        i = i + start
        keep = i != j
        out |= set(zip(i[keep].tolist(), j[keep].tolist()))
    return out


@pytest.mark.parametrize("d", [2, 3])
@pytest.mark.parametrize("periodic", [None, False, True], ids=["free", "walls", "periodic"])
def test_sparse_cloud_over_a_million_cutoffs(d, periodic):
    """~2000 particles spread over 10^6 cutoffs per axis, a handful of close pairs planted.

    Memory must not scale with the volume of the domain (10^12 / 10^18 cells): this runs in well
    under a second.
    """
    g = _gen(60 + d)
    n, cutoff, extent = 2000, 1.0, 1.0e6
    x = torch.rand(n, d, generator=g, dtype=F64) * extent
    planted = []
    for k in range(0, 60, 6):  # pairs (k, k+1) and a triple (k+2, k+3, k+4)
        for m in (1, 3, 4):
            src = k if m == 1 else k + 2
            direction = torch.randn(d, generator=g, dtype=F64)
            offset = direction / direction.norm() * (0.2 + 0.6 * float(torch.rand((), generator=g)))
            x[k + m] = x[src] + offset * (0.5 if m == 4 else 1.0)
            planted.append((src, k + m))
    x = x.clamp(0.0, extent)
    domain = None if periodic is None else Domain((0.0,) * d, (extent,) * d, periodic)
    t0 = time.perf_counter()
    p = find_pairs(x, cutoff=cutoff, domain=domain)
    elapsed = time.perf_counter() - t0
    check_invariants(p, x, cutoff, domain)
    expected = _chunked_reference(x, cutoff, domain)
    assert _pair_set(p) == expected and p.num_pairs == len(expected)
    for i, j in planted:
        assert (i, j) in expected and (j, i) in expected
    assert elapsed < 10.0, f"sparse search took {elapsed:.2f} s"


# ----------------------------------------------------------------------------------------------
# periodic corner cases


@DTYPES
@ROWS
@pytest.mark.parametrize("d", [1, 2, 3])
@pytest.mark.parametrize("width", [2.0, 2.5, 3.0])
def test_narrow_periodic_box(d, dtype, width, rows_per_cutoff):
    """Periodic boxes only 2, 2.5 and 3 cutoffs wide: every pair once, with its minimum image."""
    cutoff = 0.8
    length = width * cutoff
    n = {1: 40, 2: 120, 3: 200}[d]
    x = _uniform(n, (0.0,) * d, (length,) * d, seed=70 + d + int(4 * width), dtype=dtype)
    for periodic in _periodic_subsets(d):
        if not any(periodic):
            continue
        domain = Domain((0.0,) * d, (length,) * d, periodic)
        assert_matches_brute_force(x, cutoff, domain, rows_per_cutoff)


@pytest.mark.parametrize("d", [1, 2, 3])
@pytest.mark.parametrize("width", [2.0, 2.5, 3.0])
def test_narrow_periodic_box_dense(d, width):
    """Dense narrow periodic box: many pairs per particle, each exactly once."""
    cutoff = 1.0
    x = _uniform({1: 30, 2: 150, 3: 300}[d], (0.0,) * d, (width,) * d, seed=80 + d)
    assert_matches_brute_force(x, cutoff, Domain((0.0,) * d, (width,) * d, True))


@DTYPES
@pytest.mark.parametrize("d", [1, 2, 3])
def test_particles_on_periodic_boundary(d, dtype):
    """Particles at ``x == lower`` and ``x == upper``: the same point under periodicity (dist 0)."""
    lower = (-1.0, 0.5, 2.0)[:d]
    size = (2.0, 3.0, 2.5)[:d]
    upper = tuple(a + s for a, s in zip(lower, size))
    g = _gen(90 + d)
    corners = torch.tensor(list(itertools.product(*[(a, b) for a, b in zip(lower, upper)])), dtype=F64)
    faces = []
    for axis in range(d):
        for value in (lower[axis], upper[axis]):
            pts = torch.tensor(lower, dtype=F64) + torch.rand(6, d, generator=g, dtype=F64) * torch.tensor(size)
            pts[:, axis] = value
            faces.append(pts)
    interior = _uniform(60, lower, upper, seed=95 + d)
    x = torch.cat([corners, *faces, interior]).to(dtype)
    for periodic in _periodic_subsets(d):
        domain = Domain(lower, upper, periodic)
        p = assert_matches_brute_force(x, 0.45, domain)
        if all(periodic):
            # All corners are one point.
            nc = corners.shape[0]
            zero = {(i, j) for i, j, dd in zip(p.receiver.tolist(), p.sender.tolist(), p.dist.tolist())
                    if dd == 0 and i < nc and j < nc}
            assert len(zero) == nc * (nc - 1)


@pytest.mark.parametrize("d", [1, 2, 3])
def test_unwrapped_positions_on_periodic_axes(d):
    """On periodic axes positions outside the box are allowed: they are wrapped for the search."""
    lower, upper = (0.0,) * d, (2.0,) * d
    x = _uniform(150, (-4.0,) * d, (6.0,) * d, seed=100 + d)
    domain = Domain(lower, upper, True)
    p = assert_matches_brute_force(x, 0.3, domain)
    q = find_pairs(domain.wrap(x), cutoff=0.3, domain=domain)
    assert _pair_set(p) == _pair_set(q)


# ----------------------------------------------------------------------------------------------
# property test


@st.composite
def _clouds(draw):
    d = draw(st.integers(1, 3))
    n = draw(st.integers(0, 60))
    periodic = tuple(draw(st.lists(st.booleans(), min_size=d, max_size=d)))
    use_domain = any(periodic) or draw(st.booleans())
    lower = tuple(draw(st.floats(-5.0, 5.0, allow_nan=False)) for _ in range(d))
    size = tuple(draw(st.floats(0.5, 10.0, allow_nan=False)) for _ in range(d))
    upper = tuple(a + s for a, s in zip(lower, size))
    size = tuple(b - a for a, b in zip(lower, upper))  # as Domain will see it
    if any(periodic):
        shortest = min(s for s, p in zip(size, periodic) if p)
        cutoff = draw(st.floats(0.05, 1.0)) * shortest / 2.0
    else:
        cutoff = draw(st.floats(0.05, 5.0))
    snap = draw(st.sampled_from([None, 2, 4, 7]))  # snap to a grid: ties, coincident points
    u = draw(st.lists(st.floats(0.0, 1.0), min_size=n * d, max_size=n * d))
    u = torch.tensor(u, dtype=F64).reshape(n, d)
    if snap is not None:
        u = torch.round(u * snap) / snap
    x = torch.tensor(lower, dtype=F64) + u * torch.tensor(size, dtype=F64)
    x = torch.minimum(torch.maximum(x, torch.tensor(lower, dtype=F64)), torch.tensor(upper, dtype=F64))
    domain = Domain(lower, upper, periodic) if use_domain else None
    rows = draw(st.sampled_from([1, 2]))
    return x, cutoff, domain, rows


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(_clouds())
def test_property_matches_brute_force(case):
    x, cutoff, domain, rows = case
    assert_matches_brute_force(x, cutoff, domain, rows)


# ----------------------------------------------------------------------------------------------
# empty and tiny inputs


@pytest.mark.parametrize("d", [1, 2, 3])
@pytest.mark.parametrize("n", [0, 1])
@pytest.mark.parametrize("with_domain", [False, True])
def test_empty_and_single(d, n, with_domain):
    x = torch.full((n, d), 0.5, dtype=F64)
    domain = Domain.unit_box(d, True) if with_domain else None
    p = find_pairs(x, cutoff=0.3, domain=domain)
    check_invariants(p, x, 0.3, domain)
    assert p.num_pairs == 0
    assert p.r_ij.shape == (0, d)
    assert p.neighbour_counts().shape == (n,)
    assert p.to_edge_index().shape == (2, 0)


def test_two_far_particles():
    x = torch.tensor([[0.0, 0.0], [5.0, 5.0]], dtype=F32)
    p = find_pairs(x, cutoff=1.0)
    check_invariants(p, x, 1.0, None)
    assert p.num_pairs == 0


# ----------------------------------------------------------------------------------------------
# bad input


@pytest.mark.parametrize(
    "position, match",
    [
        (torch.tensor([[0.0, 0.0], [float("nan"), 0.1]], dtype=F64), "non-finite"),
        (torch.tensor([[0.0, float("inf")], [0.0, 0.1]], dtype=F64), "non-finite"),
        (torch.tensor([[0.0, -float("inf")]], dtype=F32), "non-finite"),
        (torch.zeros(5, dtype=F64), r"shape \[N, d\]"),
        (torch.zeros(5, 4, dtype=F64), r"shape \[N, d\]"),
        (torch.zeros(2, 3, 1, dtype=F64), r"shape \[N, d\]"),
        (torch.zeros(5, 2, dtype=torch.int64), "dtype"),
        (torch.zeros(5, 2, dtype=torch.float16), "dtype"),
        ([[0.0, 0.0]], "torch.Tensor"),
    ],
    ids=["nan", "inf", "-inf", "1d", "d4", "3d-tensor", "int64", "float16", "list"],
)
def test_bad_positions(position, match):
    with pytest.raises(ValueError, match=match):
        find_pairs(position, cutoff=0.5)


@pytest.mark.parametrize("cutoff", [0.0, -1.0, float("nan"), float("inf")])
def test_bad_cutoff(cutoff):
    with pytest.raises(ValueError, match="cutoff"):
        find_pairs(torch.zeros(3, 2, dtype=F64), cutoff=cutoff)


def test_particle_outside_closed_domain():
    domain = Domain((0.0, 0.0), (1.0, 1.0), (True, False))
    x = torch.tensor([[0.5, 0.5], [0.2, 1.0 + 1e-9]], dtype=F64)
    with pytest.raises(ValueError, match="outside the non-periodic domain"):
        find_pairs(x, cutoff=0.1, domain=domain)
    # Outside on the periodic axis only is fine.
    find_pairs(torch.tensor([[1.5, 0.5], [-0.2, 1.0]], dtype=F64), cutoff=0.1, domain=domain)


@pytest.mark.parametrize("length", [1.0, 1.99])
def test_periodic_box_narrower_than_two_cutoffs(length):
    domain = Domain((0.0, 0.0), (length, 5.0), (True, False))
    x = torch.tensor([[0.5, 0.5]], dtype=F64)
    with pytest.raises(ValueError, match=r"periodic axis 0 .* less than 2 \* cutoff"):
        find_pairs(x, cutoff=1.0, domain=domain)
    # A closed axis may be as narrow as it likes.
    find_pairs(x, cutoff=1.0, domain=Domain((0.0, 0.0), (length, 5.0), False))


def test_periodic_box_exactly_two_cutoffs_allowed():
    x = _uniform(50, (0.0, 0.0), (2.0, 2.0), seed=3)
    assert_matches_brute_force(x, 1.0, Domain((0.0, 0.0), (2.0, 2.0), True))


def test_domain_dimension_mismatch():
    with pytest.raises(ValueError, match="domain has d = 3 but position has d = 2"):
        find_pairs(torch.zeros(4, 2, dtype=F64), cutoff=0.1, domain=Domain.unit_box(3))


# ----------------------------------------------------------------------------------------------
# gradients


@pytest.mark.parametrize("periodic", [False, True])
def test_find_pairs_is_differentiable(periodic):
    d = 3
    domain = Domain.unit_box(d, periodic)
    x = _uniform(80, (0.0,) * d, (1.0,) * d, seed=110).requires_grad_(True)
    p = find_pairs(x, cutoff=0.3, domain=domain)
    assert p.r_ij.requires_grad and p.dist.requires_grad
    loss = (p.dist ** 3).sum() + (p.r_ij[:, 0] * p.r_ij[:, 1]).sum()
    (grad,) = torch.autograd.grad(loss, x)
    ref = brute_force_pairs(x, cutoff=0.3, domain=domain)
    ref_loss = (ref.dist ** 3).sum() + (ref.r_ij[:, 0] * ref.r_ij[:, 1]).sum()
    (ref_grad,) = torch.autograd.grad(ref_loss, x)
    torch.testing.assert_close(grad, ref_grad)
    # Finite differences on a small system (no pair crosses the cutoff under the perturbation).
    y = _uniform(12, (0.0,) * d, (1.0,) * d, seed=111).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda z: find_pairs(z, cutoff=0.5, domain=domain).dist, (y,))
    assert torch.autograd.gradcheck(lambda z: find_pairs(z, cutoff=0.5, domain=domain).r_ij, (y,))


def test_no_grad_input_gives_no_graph():
    x = _uniform(30, (0.0, 0.0), (1.0, 1.0), seed=112)
    p = find_pairs(x, cutoff=0.4)
    assert not p.r_ij.requires_grad and not p.dist.requires_grad


def test_pair_distance_gradient_at_zero():
    r = torch.zeros(4, 3, dtype=F64, requires_grad=True)
    with torch.no_grad():
        r[1] = torch.tensor([3.0, 4.0, 0.0])
    dist = pair_distance(r)
    torch.testing.assert_close(dist.detach(), torch.tensor([0.0, 5.0, 0.0, 0.0], dtype=F64))
    dist.sum().backward()
    assert bool(torch.isfinite(r.grad).all())
    torch.testing.assert_close(r.grad[0], torch.zeros(3, dtype=F64))
    torch.testing.assert_close(r.grad[1], torch.tensor([0.6, 0.8, 0.0], dtype=F64))


def test_pair_distance_at_zero_in_every_derivative_mode():
    """Without derivatives the plain root equals the guarded one bitwise; forward mode and
    ``torch.func`` get the guarded one (a finite derivative at r = 0) too."""
    r = torch.randn(50, 2, dtype=F64, generator=torch.Generator().manual_seed(5))
    r[::7] = 0.0
    guarded = pair_distance(r.clone().requires_grad_(True)).detach()
    assert torch.equal(pair_distance(r), guarded)
    tangent = torch.ones_like(r)
    _, jvp = torch.func.jvp(pair_distance, (r,), (tangent,))
    assert bool(torch.isfinite(jvp).all()) and bool((jvp[::7] == 0).all())
    with torch.autograd.forward_ad.dual_level():
        dual = torch.autograd.forward_ad.make_dual(r, tangent)
        forward = torch.autograd.forward_ad.unpack_dual(pair_distance(dual)).tangent
    torch.testing.assert_close(forward, jvp, rtol=0, atol=0)
    grad = torch.func.grad(lambda z: pair_distance(z).sum())(r)
    assert bool(torch.isfinite(grad).all()) and bool((grad[::7] == 0).all())


def test_coincident_particles_finite_gradient():
    x = torch.tensor([[0.1, 0.1], [0.1, 0.1], [0.3, 0.1]], dtype=F64, requires_grad=True)
    p = find_pairs(x, cutoff=0.5)
    p.dist.sum().backward()
    assert bool(torch.isfinite(x.grad).all())


# ----------------------------------------------------------------------------------------------
# orderings


@pytest.mark.parametrize("d", [1, 2, 3])
@pytest.mark.parametrize("periodic", [False, True])
def test_cell_order_permutation(d, periodic):
    x = _uniform(400, (0.0,) * d, (3.0,) * d, seed=120 + d)
    domain = Domain((0.0,) * d, (3.0,) * d, periodic)
    cutoff = 0.35
    perm = cell_order(x, cell_size=cutoff, domain=domain)
    assert perm.dtype == torch.int64
    assert torch.equal(torch.sort(perm).values, torch.arange(x.shape[0]))
    # Also without a domain.
    perm_free = cell_order(x, cell_size=cutoff)
    assert torch.equal(torch.sort(perm_free).values, torch.arange(x.shape[0]))

    ref = find_pairs(x, cutoff=cutoff, domain=domain)
    got = assert_matches_brute_force(x[perm], cutoff, domain)
    # Map the permuted indices back: particle k of x[perm] is particle perm[k] of x.
    mapped = NeighbourPairs(perm[got.receiver], perm[got.sender], got.r_ij, got.dist, got.num_particles,
                            got.cutoff, domain)
    assert_same_pairs(mapped, ref)


def test_cell_order_empty():
    assert cell_order(torch.zeros(0, 2, dtype=F64), cell_size=0.1).shape == (0,)


@pytest.mark.parametrize(
    "d, periodic, width",
    [(1, False, 4.0), (2, False, 4.0), (3, False, 4.0), (1, True, 2.5), (2, True, 2.5), (3, True, 2.0),
     (2, (True, False), 3.0), (3, (False, True, True), 3.0), (3, True, 5.0)],
)
def test_input_in_search_order(d, periodic, width):
    """Positions already in the search's own order skip the final sort; the result must still be
    sorted by (receiver, sender) and complete."""
    x = _uniform(300, (0.0,) * d, (width,) * d, seed=130 + d)
    domain = Domain((0.0,) * d, (width,) * d, periodic)
    for rows in (1, 2):
        order = _row_index(x, 1.0, domain, rows).order
        xs = x[order]
        assert torch.equal(_row_index(xs, 1.0, domain, rows).order, torch.arange(x.shape[0]))
        assert_matches_brute_force(xs, 1.0, domain, rows)


@pytest.mark.parametrize("d", [1, 2, 3])
def test_input_in_search_order_read_in_place(d):
    """Positions in search order are read where they lie (no reordering copy): also a contiguous
    view that starts mid-row of its storage, and a non-contiguous one, give the brute-force pairs."""
    x = _uniform(300, (0.0,) * d, (4.0,) * d, seed=150 + d)
    xs = x[_row_index(x, 1.0, None, 2).order]
    assert _row_index(xs, 1.0, None, 2).in_order
    shifted = torch.empty(xs.numel() + 1, dtype=xs.dtype)
    shifted[1:] = xs.reshape(-1)
    offset_view = shifted[1:].view(-1, d)  # storage offset 1: no complex view of its rows
    wide = torch.zeros(xs.shape[0], d + 1, dtype=xs.dtype)
    wide[:, :d] = xs
    for positions in (xs, offset_view, wide[:, :d]):
        assert_matches_brute_force(positions, 1.0, None, 2)


def test_rank_order_pairs_are_sorted():
    """The rank-space kernel itself returns (receiver, sender) in ascending order."""
    x = _uniform(500, (0.0, 0.0), (6.0, 6.0), seed=140)
    domain = Domain((0.0, 0.0), (6.0, 6.0), (True, False))
    index = _row_index(x, 0.7, domain, 2)
    recv, send, _, _ = _pairs_in_rank_order(x, 0.7, index, domain)
    key = recv * x.shape[0] + send
    assert bool((key[1:] > key[:-1]).all())


# ----------------------------------------------------------------------------------------------
# re-evaluation


def test_at_reevaluates_geometry():
    domain = Domain.unit_box(2, True)
    x = _uniform(200, (0.0, 0.0), (1.0, 1.0), seed=150)
    p = find_pairs(x, cutoff=0.15, domain=domain)
    q = p.at(x)
    torch.testing.assert_close(q.r_ij, p.r_ij)
    torch.testing.assert_close(q.dist, p.dist)
    y = domain.wrap(x + 0.01 * torch.randn(x.shape, generator=_gen(151), dtype=F64))
    q = p.at(y)
    ref = domain.minimum_image(y[p.receiver] - y[p.sender])
    torch.testing.assert_close(q.r_ij, ref)
    torch.testing.assert_close(q.dist, ref.norm(dim=1))
    assert torch.equal(q.receiver, p.receiver) and torch.equal(q.sender, p.sender)
    assert q.domain is domain and q.cutoff == p.cutoff and q.num_particles == p.num_particles



def test_at_the_same_unchanged_positions_reuses_the_geometry():
    x = _uniform(200, (0.0, 0.0), (1.0, 1.0), seed=152)
    p = find_pairs(x, cutoff=0.15)
    assert p.at(x) is p  # the tensor it was computed from: nothing to compute
    twin = x.clone()  # equal values, another tensor: evaluated afresh
    q = p.at(twin)
    assert q is not p and q.at(twin) is q
    torch.testing.assert_close(q.r_ij, p.r_ij, rtol=0, atol=0)
    x[:, 0] += 0.01  # changed in place: its version moved on, so the old geometry is stale
    moved = p.at(x)
    assert moved is not p
    torch.testing.assert_close(moved.r_ij, x[p.receiver] - x[p.sender], rtol=0, atol=0)


def test_at_never_reuses_a_geometry_with_a_graph():
    # A graph may have been freed by a backward pass: each call with gradients builds its own.
    x = _uniform(100, (0.0, 0.0), (1.0, 1.0), seed=153).requires_grad_(True)
    p = find_pairs(x, cutoff=0.2)
    for _ in range(2):
        q = p.at(x)
        assert q is not p and q.dist.requires_grad
        q.dist.sum().backward()
    assert x.grad is not None and bool(torch.isfinite(x.grad).all())
    with torch.no_grad():
        cold = p.at(x)
        assert cold.at(x) is cold  # without autograd the geometry is reused


# ----------------------------------------------------------------------------------------------
# batches of scenes and the solver's order


@pytest.mark.parametrize("d, periodic", [(2, False), (2, (True, False)), (3, True)])
def test_batch_pairs_never_join_scenes(d, periodic):
    """Scenes concatenated with a batch index: the pairs are brute force's pairs within each scene."""
    g = _gen(160 + d)
    x = torch.rand(400, d, generator=g, dtype=F64) * 2.0
    batch = torch.randint(0, 4, (400,), generator=g)
    domain = Domain((0.0,) * d, (2.0,) * d, periodic)
    got = find_pairs(x, cutoff=0.3, domain=domain, batch=batch)
    ref = brute_force_pairs(x, cutoff=0.3, domain=domain)
    same = batch[ref.receiver] == batch[ref.sender]
    assert bool(((batch[ref.receiver] != batch[ref.sender]).any()))  # not vacuous: scenes overlap in space
    assert torch.equal(got.receiver, ref.receiver[same]) and torch.equal(got.sender, ref.sender[same])
    torch.testing.assert_close(got.r_ij, ref.r_ij[same], rtol=0, atol=1e-12)
    # Each scene alone gives the same pairs.
    for b in range(4):
        idx = (batch == b).nonzero().squeeze(1)
        alone = find_pairs(x[idx], cutoff=0.3, domain=domain)
        mask = batch[got.receiver] == b
        assert torch.equal(idx[alone.receiver], got.receiver[mask])
        assert torch.equal(idx[alone.sender], got.sender[mask])


def test_batch_rejects_bad_input():
    x = torch.rand(10, 2, dtype=F64)
    for bad, match in ((torch.zeros(10, dtype=torch.int32), "int64"), (torch.zeros(9, dtype=torch.int64), "shape"),
                       (-torch.ones(10, dtype=torch.int64), ">= 0")):
        with pytest.raises(ValueError, match=match):
            find_pairs(x, cutoff=0.2, batch=bad)


@pytest.mark.parametrize("d, periodic", [(2, False), (2, True), (3, (True, False, True))])
def test_cell_order_is_the_search_order(d, periodic):
    """After ``permute(cell_order(x, cell_size=c))`` a search with cutoff c needs no reorder."""
    x = _uniform(500, (0.0,) * d, (3.0,) * d, seed=170 + d)
    domain = Domain((0.0,) * d, (3.0,) * d, periodic)
    xs = x[cell_order(x, cell_size=0.4, domain=domain)]
    assert torch.equal(_row_index(xs, 0.4, domain, default_rows_per_cutoff(d)).order, torch.arange(x.shape[0]))


@pytest.mark.parametrize("n", [1, 7, 100_003])
def test_floor_divide_matches_torch(n):
    """The dense rows' receivers (multiply and shift) against torch's division."""
    got = torch.sort(torch.randint(0, n, (n,), generator=_gen(n)))[0]
    out = torch.empty_like(got)
    assert torch.equal(candidates_module._floor_divide(got, 34, n, out=out), torch.div(got, 34, rounding_mode="floor"))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("cutoff", [1e-3, 0.1, 0.3, 1.0, math.sqrt(5.0), 2.6 / 3.0, 7.25, 1e4])
def test_distance_sq_threshold_against_vectorised_sqrt(dtype, cutoff):
    """The squared-distance threshold against torch's vectorised ``sqrt`` (the one ``dist`` comes
    from) on the 400 values around it: ``s <= threshold`` exactly where ``sqrt(s) < cutoff``. This
    holds because that ``sqrt`` is monotone there; it need not be correctly rounded."""
    threshold = candidates_module.distance_sq_threshold(cutoff, dtype)
    bits = torch.int32 if dtype == torch.float32 else torch.int64
    ladder = (threshold.reshape(1).view(bits) + torch.arange(-200, 201, dtype=bits)).view(dtype)
    below = torch.sqrt(ladder) < torch.tensor(cutoff, dtype=dtype)
    assert torch.equal(below, ladder <= threshold)
    assert bool(below[200]) and not bool(below[201])


@pytest.mark.parametrize("divisor", [1, 2, 3, 7, 34, 64, 1000, 2**20 + 1])
@pytest.mark.parametrize("bound", [1, 2, 1000, 2**20, 2**31 - 5, 2**40 + 3])
def test_floor_divide_by_multiplication_is_exact(divisor, bound):
    """Multiply-and-shift division against ``torch.div`` at both ends of the range and the values
    next to every multiple of the divisor there (where a rounding error would show)."""
    ends = torch.tensor([0, 1, bound - 2, bound - 1], dtype=torch.int64).clamp(0, bound - 1)
    multiples = torch.arange(max(bound // divisor - 1000, 0) * divisor, bound, divisor, dtype=torch.int64)
    values = torch.cat([ends, multiples, multiples - 1, multiples + 1, multiples + divisor - 1,
                        torch.randint(0, bound, (1000,), generator=_gen(divisor + bound % 97))])
    values = values[(values >= 0) & (values < bound)]
    out = torch.empty_like(values)
    got = candidates_module._floor_divide(values, divisor, bound, out=out)
    assert got is out and torch.equal(got, torch.div(values, divisor, rounding_mode="floor"))
