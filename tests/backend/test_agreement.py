"""The CPU fast paths agree with the plain-torch reference path: primitive by primitive, and over
solver runs of the acceptance scenes.

Both paths are taken explicitly (``use_fast_paths(True)`` / ``reference_path()``), so these tests
compare them whatever ``TORCHSPH_REFERENCE`` says.
"""

from __future__ import annotations

import pytest
import torch

from torchsph import backend
from torchsph.backend import reference_path, use_fast_paths
from torchsph.integrate.loop import simulate
from torchsph.neighbours import Domain, build_verlet_list, cell_order, find_pairs
from torchsph.cases import build_scene
from torchsph.cases.dam_break import DamBreakConfig
from torchsph.cases.hydrostatic import HydrostaticConfig
from torchsph.cases.lid_driven_cavity import LidDrivenCavityConfig
from torchsph.cases.poiseuille import PoiseuilleConfig
from torchsph.cases.taylor_green import TaylorGreenConfig
from torchsph.integrate.setup import build_step
from torchsph.sph.scatter import sum_over_neighbours, sum_weighted_senders

FLOATS = [torch.float32, torch.float64]
# Long enough for the split gathers (2^15 indices and more), short enough to stay quick.
LONG = 3 * (1 << 15) + 7


def _gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def both(fn, *args, **kwargs):
    """``fn`` on the fast path and on the reference path: ``(fast, reference)``."""
    with use_fast_paths(True):
        fast = fn(*args, **kwargs)
    with reference_path():
        ref = fn(*args, **kwargs)
    return fast, ref


@pytest.fixture(params=[1, 2], ids=lambda t: f"threads{t}")
def threads(request):
    before = torch.get_num_threads()
    torch.set_num_threads(request.param)
    yield request.param
    torch.set_num_threads(before)


def test_the_switch_is_scoped_and_non_cpu_tensors_take_the_reference():
    outer = backend.fast_paths_enabled()
    with reference_path():
        assert not backend.fast_paths_enabled() and not backend.fast_paths(torch.zeros(1))
        with use_fast_paths(True):
            assert backend.fast_paths(torch.zeros(1))
        assert not backend.fast_paths_enabled()
    assert backend.fast_paths_enabled() == outer
    with use_fast_paths(True):
        assert not backend.fast_paths(torch.zeros(1, device="meta"))
        assert backend.complex_rows(torch.zeros(4, 2, device="meta")) is None
    with reference_path():
        assert backend.complex_rows(torch.zeros(4, 2)) is None


def test_the_environment_variable_forces_the_reference_path():
    import subprocess
    import sys

    code = "import torchsph.backend as b; print(b.fast_paths_enabled())"
    for value, expected in (("1", "False"), ("0", "True"), ("", "True")):
        env = {**__import__("os").environ, "TORCHSPH_REFERENCE": value}
        out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
        assert out.stdout.strip() == expected, value


# ------------------------------------------------------------------------------------------------
# primitives: the same arithmetic on both paths, so bitwise equal


@pytest.mark.parametrize("dtype", FLOATS)
@pytest.mark.parametrize("d", [1, 2, 3])
@pytest.mark.parametrize("size", [0, 1000, LONG])
def test_gather_rows_and_values(dtype, d, size, threads):
    values = torch.randn(5000, d, generator=_gen(0), dtype=torch.float64).to(dtype)
    index = torch.randint(0, 5000, (size,), generator=_gen(1))
    fast, ref = both(backend.gather_rows, values, index)
    assert torch.equal(fast, ref)
    fast, ref = both(backend.gather_rows, values[:, 0].contiguous(), index)
    assert torch.equal(fast, ref)
    out_fast, out_ref = torch.empty(size, dtype=dtype), torch.empty(size, dtype=dtype)
    both(lambda: backend.gather_values(values[:, 0].contiguous(), index,
                                       out=out_fast if backend.fast_paths_enabled() else out_ref))
    assert torch.equal(out_fast, out_ref)


@pytest.mark.parametrize("dtype", FLOATS)
@pytest.mark.parametrize("d", [1, 2, 3])
def test_gather_rows_gradients(dtype, d, threads):
    values = torch.randn(3000, d, generator=_gen(2), dtype=torch.float64).to(dtype)
    index = torch.randint(0, 3000, (LONG,), generator=_gen(3))
    weight = torch.randn(LONG, d, generator=_gen(4), dtype=torch.float64).to(dtype)

    def grad():
        v = values.clone().requires_grad_()
        (backend.gather_rows(v, index) * weight).sum().backward()
        return v.grad

    fast, ref = both(grad)
    if threads == 1:
        assert torch.equal(fast, ref)  # both backward passes are the same index_add
    else:
        # The split gather's adjoint (scatter_add over the per-thread rows) adds an index's repeated
        # terms in another order: each gradient entry within (repeats + 1) ulps of the sum of |terms|.
        magnitude = torch.zeros_like(values).index_add_(0, index, weight.abs())
        repeats = torch.bincount(index, minlength=values.shape[0]).to(dtype).unsqueeze(1)
        assert bool(((fast - ref).abs() <= 2.0 * (repeats + 1.0) * torch.finfo(dtype).eps * magnitude).all())


@pytest.mark.parametrize("dtype", FLOATS)
@pytest.mark.parametrize("d", [1, 2, 3])
def test_scaled_rows_values_and_gradients(dtype, d):
    scale = torch.randn(4000, generator=_gen(5), dtype=torch.float64).to(dtype)
    vectors = torch.randn(4000, d, generator=_gen(6), dtype=torch.float64).to(dtype)
    fast, ref = both(backend.scaled_rows, scale, vectors)
    assert torch.equal(fast, ref)

    def grads():
        s, v = scale.clone().requires_grad_(), vectors.clone().requires_grad_()
        (backend.scaled_rows(s, v) * vectors).sum().backward()
        return s.grad, v.grad

    (fs, fv), (rs, rv) = both(grads)
    assert torch.equal(fv, rv)
    # The scale's adjoint sums d products per row: complex conjugate products (fast) and a broadcast
    # reduction (reference) may round that sum differently.
    torch.testing.assert_close(fs, rs, rtol=4 * torch.finfo(dtype).eps, atol=0.0)


@pytest.mark.parametrize("dtype", FLOATS)
@pytest.mark.parametrize("d", [1, 2, 3])
def test_where_rows(dtype, d):
    mask = torch.rand(3000, generator=_gen(7)) < 0.6
    rows = torch.randn(3000, d, generator=_gen(8), dtype=torch.float64).to(dtype)
    other = torch.randn(3000, d, generator=_gen(9), dtype=torch.float64).to(dtype)
    for alternative in (other, 0.0, -2.5):
        fast, ref = both(backend.where_rows, mask, rows, alternative)
        assert torch.equal(fast, ref)

    def grads():
        r, o = rows.clone().requires_grad_(), other.clone().requires_grad_()
        (backend.where_rows(mask, r, o) * rows).sum().backward()
        return r.grad, o.grad

    (fr, fo), (rr, ro) = both(grads)
    assert torch.equal(fr, rr) and torch.equal(fo, ro)


@pytest.mark.parametrize("dtype", FLOATS)
@pytest.mark.parametrize("size", [0, 17, LONG])
def test_selections(dtype, size):
    values = torch.rand(size, generator=_gen(10), dtype=torch.float64).to(dtype)
    bound = torch.tensor(0.3, dtype=dtype)
    fast, ref = both(backend.true_indices, values < 0.5)
    assert torch.equal(fast, ref) and fast.dtype == ref.dtype == torch.int64
    mask_fast, mask_ref = torch.empty(size, dtype=torch.bool), torch.empty(size, dtype=torch.bool)
    with use_fast_paths(True):
        fast = backend.indices_at_most(values, bound, mask_fast)
    with reference_path():
        ref = backend.indices_at_most(values, bound, mask_ref)
    assert torch.equal(fast, ref) and torch.equal(mask_fast, mask_ref)
    traced = values.clone().requires_grad_()
    fast, ref = both(backend.indices_at_most, traced, bound)
    assert torch.equal(fast, ref)


@pytest.mark.parametrize("dtype", [torch.int64, torch.float64])
def test_order_checks_and_counts(dtype):
    key = torch.sort(torch.randint(0, 50, (1000,), generator=_gen(11))).values.to(dtype)
    for k in (key, key.flip(0), key[:1], key[:0]):
        fast, ref = both(backend.is_ascending, k)
        assert fast == ref
    counts = torch.randint(0, 40, (999,), generator=_gen(12))
    assert both(backend.total_and_max, counts)[0] == both(backend.total_and_max, counts)[1]
    assert both(backend.total_and_max, counts)[0] == (int(counts.sum()), int(counts.max()))


@pytest.mark.parametrize("dtype", [torch.int64, torch.float64, torch.complex128])
def test_repeated_values(dtype):
    values = torch.randn(300, generator=_gen(13), dtype=torch.float64).to(dtype)
    counts = torch.randint(0, 5, (300,), generator=_gen(14))
    total = int(counts.sum())
    for v, c, t in ((values, counts, total), (values[100:200], counts[100:200], int(counts[100:200].sum())),
                    (values[:0], counts[:0], 0)):
        fast, ref = both(backend.repeated_values, v, c, t)
        assert torch.equal(fast, ref) and fast.dtype == ref.dtype == dtype and fast.shape == (t,)
    assert torch.equal(ref, torch.repeat_interleave(values[:0], counts[:0]))


@pytest.mark.parametrize("out_dtype", [torch.int32, torch.int64])
def test_sorted_insertion_points(out_dtype):
    keys = torch.sort(torch.randint(0, 50, (1000,), generator=_gen(15))).values
    queries = torch.arange(-2, 53)
    for k in (keys, keys[:0]):
        fast, ref = both(backend.sorted_insertion_points, k, queries, out_dtype)
        assert torch.equal(fast, ref) and fast.dtype == ref.dtype == out_dtype
    assert torch.equal(ref, torch.zeros(55, dtype=out_dtype))
    assert torch.equal(both(backend.sorted_insertion_points, keys, queries, torch.int64)[0],
                       torch.searchsorted(keys, queries))


@pytest.mark.parametrize("nbytes", [0, 100, 8 << 20])
def test_empty_bytes(nbytes):
    fast, ref = both(backend.empty_bytes, nbytes, torch.device("cpu"))
    assert fast.shape == ref.shape == (nbytes,) and fast.dtype == ref.dtype == torch.uint8


@pytest.mark.parametrize("dtype", FLOATS)
def test_safe_sqrt_values_and_gradients(dtype):
    sq = torch.rand(1000, generator=_gen(13), dtype=torch.float64).to(dtype)
    sq[::7] = 0.0
    fast, ref = both(backend.safe_sqrt, sq)
    assert torch.equal(fast, ref)

    def grad():
        s = sq.clone().requires_grad_()
        backend.safe_sqrt(s).sum().backward()
        return s.grad

    fast, ref = both(grad)
    assert torch.equal(fast, ref) and bool(torch.isfinite(fast).all())


# ------------------------------------------------------------------------------------------------
# the sums over neighbours: CSR products (fast) against index_add (reference)


def _cloud(n=800, d=2, dtype=torch.float64, seed=0):
    x = torch.rand(n, d, generator=_gen(seed), dtype=torch.float64).to(dtype) * 8.0
    return find_pairs(x, cutoff=1.0)


@pytest.mark.parametrize("dtype", FLOATS)
@pytest.mark.parametrize("d", [2, 3])
@pytest.mark.parametrize("trailing", [(), (2,), (3,)])
def test_sum_over_neighbours(dtype, d, trailing):
    pairs = _cloud(d=d, dtype=dtype)
    values = torch.randn(pairs.num_pairs, *trailing, generator=_gen(14), dtype=torch.float64).to(dtype)
    fast, ref = both(sum_over_neighbours, values, pairs, pairs.num_particles)
    if trailing:
        # Every row is summed in pair order from zero on both paths: the same sums.
        assert torch.equal(fast, ref)
    else:
        # A sparse matrix-vector product may split a row's sum (vectorised partial sums): within
        # (k + 1) ulps of the sum of the row's k |terms|.
        counts = torch.bincount(pairs.receiver, minlength=pairs.num_particles).to(dtype)
        magnitude = torch.zeros_like(fast).index_add_(0, pairs.receiver, values.abs())
        assert bool(((fast - ref).abs() <= 2.0 * (counts + 1.0) * torch.finfo(dtype).eps * magnitude).all())

    def grad():
        v = values.clone().requires_grad_()
        out = sum_over_neighbours(v, pairs, pairs.num_particles)
        (out ** 2).sum().backward()
        return v.grad, out.detach()

    (fast_grad, fast_out), (ref_grad, ref_out) = both(grad)
    # On both paths the adjoint is the gather of 2 out_i at the receivers.
    assert torch.equal(fast_grad, 2.0 * fast_out[pairs.receiver])
    assert torch.equal(ref_grad, 2.0 * ref_out[pairs.receiver])


@pytest.mark.parametrize("dtype", FLOATS)
@pytest.mark.parametrize("d", [2, 3])
@pytest.mark.parametrize("columns", [None, 2])
def test_sum_weighted_senders(dtype, d, columns):
    pairs = _cloud(d=d, dtype=dtype)
    n = pairs.num_particles
    weight = torch.randn(pairs.num_pairs, generator=_gen(15), dtype=torch.float64).to(dtype)
    shape = (n,) if columns is None else (n, columns)
    values = torch.randn(*shape, generator=_gen(16), dtype=torch.float64).to(dtype)
    fast, ref = both(sum_weighted_senders, weight, values, pairs)
    # The CSR product may fuse each product into its row's sum; index_add adds rounded products.
    # Either way a row of k terms is within k ulps of the exact sum of its |terms|.
    bound = _row_bound(weight, values, pairs, dtype)
    assert bool(((fast - ref).abs() <= bound).all())

    def grads():
        w, v = weight.clone().requires_grad_(), values.clone().requires_grad_()
        sum_weighted_senders(w, v, pairs).sum().backward()
        return w.grad, v.grad

    (fw, fv), (rw, rv) = both(grads)
    torch.testing.assert_close(fw, rw, rtol=4 * torch.finfo(dtype).eps, atol=0.0)
    torch.testing.assert_close(fv, rv, rtol=0.0, atol=float(64 * torch.finfo(dtype).eps * weight.abs().max() * 40))


def _row_bound(weight, values, pairs, dtype):
    terms = (weight if values.dim() == 1 else weight.unsqueeze(1)).abs() * values.abs()[pairs.sender]
    magnitude = torch.zeros_like(values).index_add_(0, pairs.receiver, terms)
    counts = torch.bincount(pairs.receiver, minlength=pairs.num_particles).to(dtype)
    counts = counts if values.dim() == 1 else counts.unsqueeze(1)
    return 2.0 * (counts + 1.0) * torch.finfo(dtype).eps * magnitude


# ------------------------------------------------------------------------------------------------
# the neighbour search: the same candidates and arithmetic per axis, so the same pairs, bitwise


def _assert_same_pairs(a, b):
    assert torch.equal(a.receiver, b.receiver) and torch.equal(a.sender, b.sender)
    assert torch.equal(a.r_ij, b.r_ij) and torch.equal(a.dist, b.dist)


@pytest.mark.parametrize("dtype", FLOATS)
@pytest.mark.parametrize("d", [2, 3])
@pytest.mark.parametrize("periodic", [False, True])
@pytest.mark.parametrize("sorted_first", [False, True], ids=["caller-order", "search-order"])
def test_find_pairs(dtype, d, periodic, sorted_first):
    n = 3000 if d == 2 else 2000
    domain = Domain((0.0,) * d, (10.0,) * d, periodic=periodic)
    x = (torch.rand(n, d, generator=_gen(17), dtype=torch.float64) * 10.0).to(dtype)
    if sorted_first:
        x = x[cell_order(x, cell_size=0.6, domain=domain)]
    fast, ref = both(find_pairs, x, cutoff=0.6, domain=domain)
    _assert_same_pairs(fast, ref)
    assert fast.num_pairs > n


def test_find_pairs_with_a_batch_and_free_space():
    x = torch.rand(1500, 2, generator=_gen(18), dtype=torch.float64) * 5.0
    batch = torch.randint(0, 3, (1500,), generator=_gen(19))
    _assert_same_pairs(*both(find_pairs, x, cutoff=0.4, batch=batch))
    _assert_same_pairs(*both(find_pairs, x, cutoff=0.4))


@pytest.mark.parametrize("d", [2, 3])
def test_verlet_within(d):
    x = torch.rand(1500, d, generator=_gen(20), dtype=torch.float64) * 6.0
    moved = x + 0.02 * torch.randn(1500, d, generator=_gen(21), dtype=torch.float64)

    def run():
        verlet = build_verlet_list(x, cutoff=0.5, skin=0.1)
        return verlet.within(moved, 0.55), verlet.within(verlet.reference_position, 0.5)

    (fa, fb), (ra, rb) = both(run)
    _assert_same_pairs(fa, ra)
    _assert_same_pairs(fb, rb)


def test_find_pairs_gradients():
    x = torch.rand(600, 2, generator=_gen(22), dtype=torch.float64) * 4.0

    def grad():
        position = x.clone().requires_grad_()
        pairs = find_pairs(position, cutoff=0.5)
        (pairs.dist ** 2).sum().backward()
        return position.grad

    fast, ref = both(grad)
    torch.testing.assert_close(fast, ref, rtol=1e-14, atol=1e-14)


# ------------------------------------------------------------------------------------------------
# solver runs of the acceptance scenes


SCENES = {
    "dam-break": DamBreakConfig(resolution=8),
    "taylor-green": TaylorGreenConfig(resolution=12),
    "poiseuille": PoiseuilleConfig(resolution=10),
    "hydrostatic": HydrostaticConfig(resolution=8),
    "lid-driven-cavity": LidDrivenCavityConfig(resolution=16),
}
STEPS = 60


@pytest.mark.parametrize("name", list(SCENES))
def test_acceptance_scenes_agree_on_both_paths(name):
    """Both paths run the same steps: the same neighbour pairs, and states equal to rounding.

    The only arithmetic that differs is ``sum_weighted_senders`` (the CSR product may fuse its
    multiply-adds): an ulp per sum, fed back through the pressure iterations and the particle motion
    of every step. The tolerance, ``1e-8`` of each field's largest magnitude after 60 steps in
    float64, is a hundred times the largest difference seen on these scenes and a million times
    below any physical effect.
    """
    scene = build_scene(SCENES[name])

    def last_frame():
        return list(simulate(scene, max_steps=STEPS, progress=False, frame_interval=1e9))[-1]

    fast, ref = both(last_frame)
    assert fast.time == ref.time and fast.time > 0
    for field in ("position", "velocity", "pressure", "density"):
        a, b = getattr(fast, field), getattr(ref, field)
        scale = float(b.abs().max())
        assert float((a - b).abs().max()) <= 1e-8 * max(scale, 1e-300), field
    cutoff = build_step(scene).support_radius
    # The same positions give the same pairs on both paths, bitwise...
    _assert_same_pairs(*both(find_pairs, ref.position, cutoff=cutoff, domain=scene.domain))
    # ... and each path's own final positions the same pairs, as sets.
    with use_fast_paths(True):
        own_fast = find_pairs(fast.position, cutoff=cutoff, domain=scene.domain)
    with reference_path():
        own_ref = find_pairs(ref.position, cutoff=cutoff, domain=scene.domain)
    n = scene.state.num_particles
    assert set((own_fast.receiver * n + own_fast.sender).tolist()) == set((own_ref.receiver * n + own_ref.sender).tolist())
