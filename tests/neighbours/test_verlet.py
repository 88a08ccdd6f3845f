"""Tests for torchsph.neighbours.verlet: lists built with a skin stay complete for ``skin / 2`` of motion."""

from __future__ import annotations

import pytest
import torch

from torchsph.backend import fast_paths_enabled
from torchsph.neighbours import Domain, VerletList, build_verlet_list, find_pairs

F64 = torch.float64


def _gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _pair_set(receiver: torch.Tensor, sender: torch.Tensor) -> set[tuple[int, int]]:
    return set(zip(receiver.tolist(), sender.tolist()))


def _move(x: torch.Tensor, max_step: float, seed: int) -> torch.Tensor:
    """Every particle moved in a random direction by a random distance ``< max_step``."""
    g = _gen(seed)
    direction = torch.randn(x.shape, generator=g, dtype=x.dtype)
    direction /= direction.norm(dim=1, keepdim=True)
    length = max_step * torch.rand(x.shape[0], 1, generator=g, dtype=x.dtype)
    length[0] = max_step * (1.0 - 1e-9)  # one particle moves (almost) the full allowed step
    return x + direction * length


@pytest.mark.parametrize("d", [1, 2, 3])
@pytest.mark.parametrize("periodic", [None, False, True, "mixed"])
def test_list_stays_complete_below_half_skin(d, periodic):
    cutoff, skin = 0.2, 0.06
    lower, upper = (0.0,) * d, (1.0,) * d
    n = {1: 100, 2: 400, 3: 600}[d]
    g = _gen(d)
    # Keep a margin from closed walls so the moved particles stay inside the domain.
    x = 0.05 + 0.9 * torch.rand(n, d, generator=g, dtype=F64)
    if periodic is None:
        domain = None
    elif periodic == "mixed":
        domain = Domain(lower, upper, (True,) + (False,) * (d - 1))
    else:
        domain = Domain(lower, upper, periodic)
    vl = build_verlet_list(x, cutoff=cutoff, skin=skin, domain=domain)
    assert isinstance(vl, VerletList)
    assert vl.cutoff == cutoff and vl.skin == skin and vl.domain is domain
    assert vl.pairs.cutoff == pytest.approx(cutoff + skin)
    assert not vl.needs_rebuild(x) and vl.max_displacement(x) == 0.0

    for seed in range(3):
        y = _move(x, 0.5 * skin, seed=100 * d + seed)
        if domain is not None:
            y = domain.wrap(y)
        assert vl.max_displacement(y) <= 0.5 * skin
        assert not vl.needs_rebuild(y)
        p = vl.at(y)
        keep = p.dist < cutoff
        fresh = find_pairs(y, cutoff=cutoff, domain=domain)
        assert _pair_set(p.receiver[keep], p.sender[keep]) == _pair_set(fresh.receiver, fresh.sender)
        assert int(keep.sum()) == fresh.num_pairs
        # Geometry of the kept pairs equals a fresh search (both sorted by (receiver, sender)).
        torch.testing.assert_close(p.r_ij[keep], fresh.r_ij)
        torch.testing.assert_close(p.dist[keep], fresh.dist)


def test_needs_rebuild_threshold():
    cutoff, skin = 0.1, 0.04
    x = torch.rand(50, 2, generator=_gen(7), dtype=F64)
    vl = build_verlet_list(x, cutoff=cutoff, skin=skin)
    y = x.clone()
    y[3, 0] += 0.49 * skin
    assert not vl.needs_rebuild(y)
    assert vl.max_displacement(y) == pytest.approx(0.49 * skin)
    y[17] += torch.tensor([0.3, 0.4], dtype=F64) * skin * 1.02  # |step| = 0.51 skin
    assert vl.needs_rebuild(y)
    assert vl.max_displacement(y) == pytest.approx(0.51 * skin)


def test_needs_rebuild_across_periodic_boundary():
    """A particle wrapped from 0.999 to 0.001 in a unit periodic box moved only 0.002."""
    domain = Domain.unit_box(1, True)
    x = torch.tensor([[0.999], [0.5], [0.25]], dtype=F64)
    vl = build_verlet_list(x, cutoff=0.1, skin=0.01, domain=domain)
    y = x.clone()
    y[0, 0] = 0.001
    assert vl.max_displacement(y) == pytest.approx(0.002)
    assert not vl.needs_rebuild(y)
    # Without the periodic axis the same change is a jump of 0.998.
    closed = build_verlet_list(x, cutoff=0.1, skin=0.01, domain=Domain.unit_box(1, False))
    assert closed.needs_rebuild(y)
    # And a real move of more than skin / 2 across the boundary is seen as such.
    y[0, 0] = 0.0051
    assert vl.needs_rebuild(y)


def test_needs_rebuild_across_periodic_boundary_3d():
    domain = Domain((0.0, -1.0, 2.0), (1.0, 1.0, 3.0), (True, True, False))
    x = torch.tensor([[0.999, 0.9995, 2.5], [0.5, 0.0, 2.5]], dtype=F64)
    vl = build_verlet_list(x, cutoff=0.2, skin=0.02, domain=domain)
    y = x.clone()
    y[0, 0], y[0, 1] = 0.001, -0.9995  # moved (0.002, 0.001)
    assert vl.max_displacement(y) == pytest.approx((0.002 ** 2 + 0.001 ** 2) ** 0.5)
    assert not vl.needs_rebuild(y)
    # The wrapped neighbour across the corner is in the list and at() gives its minimum image.
    p = vl.at(y)
    assert vl.pairs.num_pairs == p.num_pairs


def test_at_is_differentiable():
    x = torch.rand(40, 3, generator=_gen(9), dtype=F64)
    vl = build_verlet_list(x, cutoff=0.3, skin=0.05)
    y = x.clone().requires_grad_(True)
    p = vl.at(y)
    p.dist.sum().backward()
    assert y.grad is not None and bool(torch.isfinite(y.grad).all())


def test_a_step_on_within_pairs_reuses_their_geometry():
    x = torch.rand(300, 2, generator=_gen(10), dtype=F64)
    vl = build_verlet_list(x, cutoff=0.1, skin=0.04)
    y = x + 0.001
    near = vl.within(y, 0.11)
    assert near.at(y) is near  # evaluated at y already (what EISPHStep.acceleration asks for)
    fresh = find_pairs(y, cutoff=0.11)
    assert near.num_pairs == fresh.num_pairs


def test_within_is_differentiable_and_equals_filtered_at():
    """``within`` at positions that need a gradient: the same pairs, geometry and gradient as
    filtering ``at`` by distance."""
    x = torch.rand(200, 2, generator=_gen(16), dtype=F64)
    vl = build_verlet_list(x, cutoff=0.1, skin=0.04)
    y = (x + 0.003).requires_grad_(True)
    near = vl.within(y, 0.11)
    full = vl.at(y)
    keep = full.dist < 0.11
    assert torch.equal(near.receiver, full.receiver[keep]) and torch.equal(near.sender, full.sender[keep])
    torch.testing.assert_close(near.dist, full.dist[keep], rtol=0, atol=0)
    (g_near,) = torch.autograd.grad(near.dist.sum(), y)
    (g_full,) = torch.autograd.grad(full.dist[keep].sum(), y)
    torch.testing.assert_close(g_near, g_full)
    # at the build's own positions the build's geometry is filtered
    own = vl.within(vl.pairs.evaluated_at, 0.1)
    keep0 = vl.pairs.dist < 0.1
    assert torch.equal(own.dist, vl.pairs.dist[keep0]) and torch.equal(own.r_ij, vl.pairs.r_ij[keep0])


def test_reference_position_is_a_copy():
    x = torch.rand(20, 2, generator=_gen(11), dtype=F64)
    vl = build_verlet_list(x, cutoff=0.3, skin=0.05)
    x += 1.0
    assert vl.needs_rebuild(x)


def test_zero_skin_equals_find_pairs():
    x = torch.rand(200, 2, generator=_gen(13), dtype=F64)
    vl = build_verlet_list(x, cutoff=0.15, skin=0.0)
    fresh = find_pairs(x, cutoff=0.15)
    assert torch.equal(vl.pairs.receiver, fresh.receiver) and torch.equal(vl.pairs.sender, fresh.sender)


def test_empty():
    x = torch.zeros(0, 2, dtype=F64)
    vl = build_verlet_list(x, cutoff=0.1, skin=0.02)
    assert vl.max_displacement(x) == 0.0 and not vl.needs_rebuild(x)
    assert vl.at(x).num_pairs == 0


@pytest.mark.parametrize("skin", [-0.01, float("nan")])
def test_bad_skin(skin):
    with pytest.raises(ValueError, match="skin"):
        build_verlet_list(torch.zeros(3, 2, dtype=F64), cutoff=0.1, skin=skin)


def test_shape_mismatch():
    vl = build_verlet_list(torch.rand(10, 2, generator=_gen(15), dtype=F64), cutoff=0.1, skin=0.02)
    with pytest.raises(ValueError, match="shape"):
        vl.needs_rebuild(torch.zeros(9, 2, dtype=F64))


@pytest.mark.parametrize("periodic", [(False, False), (True, False)])
def test_within_equals_a_fresh_search_at_the_smaller_radius(periodic):
    """``within`` keeps exactly the pairs a search at ``radius`` finds (list order, same geometry)."""
    domain = Domain((0.0, 0.0), (8.0, 8.0), periodic)
    x = 8.0 * torch.rand(300, 2, generator=_gen(3), dtype=F64)
    verlet = build_verlet_list(x, cutoff=1.0, skin=0.4, domain=domain)
    moved = _move(x, 0.1, seed=4)
    moved = torch.stack([moved[:, 0].remainder(8.0) if periodic[0] else moved[:, 0].clamp(0.0, 8.0),
                         moved[:, 1].clamp(0.0, 8.0)], dim=1)
    pairs = verlet.within(moved, 1.2)
    fresh = find_pairs(moved, cutoff=1.2, domain=domain)
    assert _pair_set(pairs.receiver, pairs.sender) == _pair_set(fresh.receiver, fresh.sender)
    key = pairs.receiver * 300 + pairs.sender
    assert bool((key[1:] > key[:-1]).all())  # still sorted by receiver, then sender
    assert torch.allclose(pairs.dist, pairs.r_ij.norm(dim=1), rtol=0, atol=1e-12)
    assert pairs.cutoff == 1.2 and bool((pairs.dist < 1.2).all())


@pytest.mark.parametrize("at_build", [False, True], ids=["moved", "at-build"])
def test_within_row_pointer_equals_one_built_from_its_receivers(at_build):
    """The compacted list's receiver rows come from the listed one's by binary search: the same
    pointer as one counted from the kept receivers, and sums over it equal ``index_add``'s."""
    from torchsph.neighbours.csr import _receiver_rows
    from torchsph.sph.scatter import sum_over_neighbours

    x = 6.0 * torch.rand(400, 2, generator=_gen(11), dtype=F64)
    x[:5] = x[0]  # coincident particles, and a few particles without any neighbour
    x[-3:] = torch.tensor([[50.0, 50.0], [60.0, 60.0], [70.0, 70.0]], dtype=F64)
    verlet = build_verlet_list(x, cutoff=1.0, skin=0.3)
    position = x if at_build else _move(x, 0.1, seed=12)  # x: the build's own tensor, distances reused
    pairs = verlet.within(position, 1.1)
    if fast_paths_enabled():  # the row pointer is the CPU fast paths' (none on the reference path)
        assert isinstance(pairs.index_cache.row_pointer, torch.Tensor)
        assert torch.equal(pairs.index_cache.row_pointer, _receiver_rows(pairs.receiver, 400))
    else:
        assert pairs.index_cache.row_pointer is None
    values = pairs.dist.unsqueeze(1) * pairs.r_ij
    expected = torch.zeros(400, 2, dtype=F64).index_add_(0, pairs.receiver, values)
    assert torch.allclose(sum_over_neighbours(values, pairs, 400), expected, rtol=1e-13, atol=1e-13)


def test_passive_particles_lose_only_their_mutual_pairs():
    """``passive``: the pairs between two passive particles are left out; every other pair stays, in
    list order, so each active receiver's row (and the CSR row pointer) is the full list's."""
    g = _gen(21)
    x = torch.rand(300, 2, generator=g, dtype=F64)
    passive = torch.rand(300, generator=g) < 0.4
    full = build_verlet_list(x, cutoff=0.1, skin=0.03)
    kept = build_verlet_list(x, cutoff=0.1, skin=0.03, passive=passive)
    mask = ~(passive[full.pairs.receiver] & passive[full.pairs.sender])
    assert 0 < int(mask.sum()) < full.pairs.num_pairs
    for name in ("receiver", "sender", "r_ij", "dist"):
        assert torch.equal(getattr(kept.pairs, name), getattr(full.pairs, name)[mask])
    moved = _move(x, 0.01, 22)
    within = kept.within(moved, 0.1)
    whole = full.within(moved, 0.1)
    keep = ~(passive[whole.receiver] & passive[whole.sender])
    assert torch.equal(within.receiver, whole.receiver[keep]) and torch.equal(within.r_ij, whole.r_ij[keep])
    if fast_paths_enabled():
        from torchsph.neighbours.csr import receiver_row_pointer

        rows = receiver_row_pointer(within)
        counts = torch.bincount(within.receiver, minlength=300)
        assert torch.equal(rows[1:] - rows[:-1], counts.to(rows.dtype))
    with pytest.raises(ValueError, match="passive"):
        build_verlet_list(x, cutoff=0.1, skin=0.03, passive=passive[:10])


@pytest.mark.parametrize("d", [1, 2, 3])
@pytest.mark.parametrize("periodic", [False, True])
@pytest.mark.parametrize("layout", ["dense", "flat"])
@pytest.mark.parametrize("cell_ordered", [False, True])
def test_passive_pairs_are_left_out_by_the_search(d, periodic, layout, cell_ordered, monkeypatch):
    """The search leaves the passive pairs out itself (their senders read from a copy at infinity):
    the same pairs, order and geometry as filtering a full search, in every layout, with periodic
    axes, in caller order and in search order; with no passive particle the full list."""
    from torchsph.neighbours import candidates
    from torchsph.neighbours.pairs import search_order

    monkeypatch.setattr(candidates, "_DENSE_SLOTS_PER_CANDIDATE", 1e9 if layout == "dense" else 0.0)
    g = _gen(31 + d)
    n = {1: 200, 2: 400, 3: 500}[d]
    x = torch.rand(n, d, generator=g, dtype=F64)
    x[:3] = x[0]  # coincident particles
    domain = Domain(lower=[0.0] * d, upper=[1.0] * d, periodic=[periodic] * d)
    cutoff, skin = {1: (0.02, 0.01), 2: (0.1, 0.03), 3: (0.15, 0.05)}[d]
    if cell_ordered:
        x = x[search_order(x, cutoff=cutoff + skin, domain=domain).order]
    passive = torch.rand(n, generator=g) < 0.5
    full = find_pairs(x, cutoff=cutoff + skin, domain=domain)
    for mask in (passive, torch.zeros(n, dtype=torch.bool), torch.ones(n, dtype=torch.bool)):
        kept = build_verlet_list(x, cutoff=cutoff, skin=skin, domain=domain, passive=mask).pairs
        keep = ~(mask[full.receiver] & mask[full.sender])
        assert int(keep.sum()) == kept.num_pairs
        for name in ("receiver", "sender", "r_ij", "dist"):
            assert torch.equal(getattr(kept, name), getattr(full, name)[keep]), name


@pytest.mark.parametrize("d", [2, 3])
@pytest.mark.parametrize("periodic", [False, True])
def test_a_list_in_search_order_equals_one_built_after_cell_order(d, periodic):
    """``search_order`` gives ``cell_order``'s permutation, and a list built on the permuted particles
    from its search structure (``ordered=``) is the list a fresh search of them builds, bitwise."""
    from torchsph.neighbours.pairs import cell_order, search_order

    x = torch.rand(600, d, generator=_gen(41), dtype=F64)
    domain = Domain(lower=[0.0] * d, upper=[1.0] * d, periodic=[periodic] + [False] * (d - 1))
    passive = torch.rand(600, generator=_gen(42)) < 0.3
    cutoff, skin = (0.1, 0.03) if d == 2 else (0.2, 0.05)
    ordered = search_order(x, cutoff=cutoff + skin, domain=domain)
    assert torch.equal(ordered.order, cell_order(x, cell_size=cutoff + skin, domain=domain))
    xs, ps = x[ordered.order], passive[ordered.order]
    reused = build_verlet_list(xs, cutoff=cutoff, skin=skin, domain=domain, passive=ps, ordered=ordered).pairs
    fresh = build_verlet_list(xs, cutoff=cutoff, skin=skin, domain=domain, passive=ps).pairs
    assert reused.num_pairs > 0
    for name in ("receiver", "sender", "r_ij", "dist"):
        assert torch.equal(getattr(reused, name), getattr(fresh, name)), name
    with pytest.raises(ValueError, match="search order"):
        build_verlet_list(xs, cutoff=cutoff, skin=2 * skin, domain=domain, ordered=ordered)
    with pytest.raises(ValueError, match="unbatched"):
        build_verlet_list(xs, cutoff=cutoff, skin=skin, domain=domain, ordered=ordered,
                          batch=torch.zeros(600, dtype=torch.int64))
    one = search_order(x[:1], cutoff=cutoff + skin, domain=domain)
    assert build_verlet_list(x[:1], cutoff=cutoff, skin=skin, domain=domain, ordered=one).pairs.num_pairs == 0
