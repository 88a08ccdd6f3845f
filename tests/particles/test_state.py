"""Tests for torchsph.particles.state: construction, validation and the (frozen) transforms."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from torchsph.particles import ParticleKind, ParticleState

F64 = torch.float64
F32 = torch.float32
FLOAT_FIELDS = ("position", "velocity", "mass", "density", "pressure")
INT_FIELDS = ("kind", "particle_id")
TENSOR_FIELDS = FLOAT_FIELDS + INT_FIELDS


def _state(n: int = 6, d: int = 2, seed: int = 0) -> ParticleState:
    g = torch.Generator().manual_seed(seed)
    kind = torch.zeros(n, dtype=torch.int64)
    kind[-2:] = int(ParticleKind.WALL)
    return ParticleState.create(
        torch.rand(n, d, generator=g, dtype=F64),
        mass=torch.rand(n, generator=g, dtype=F64) + 0.5,
        density=1000.0,
        velocity=torch.randn(n, d, generator=g, dtype=F64),
        pressure=torch.randn(n, generator=g, dtype=F64),
        kind=kind,
        time=0.25,
    )


def _fields(n: int = 4, d: int = 2) -> dict:
    return dict(
        position=torch.zeros(n, d, dtype=F64),
        velocity=torch.zeros(n, d, dtype=F64),
        mass=torch.ones(n, dtype=F64),
        density=torch.ones(n, dtype=F64),
        pressure=torch.zeros(n, dtype=F64),
        kind=torch.zeros(n, dtype=torch.int64),
        particle_id=torch.arange(n),
    )


# ---------------------------------------------------------------------------------------------- create


@pytest.mark.parametrize("dtype", [F64, F32])
@pytest.mark.parametrize("d", [1, 2, 3])
def test_create_broadcasts_scalars_and_fills_defaults(dtype: torch.dtype, d: int) -> None:
    n = 5
    pos = torch.rand(n, d, dtype=dtype)
    s = ParticleState.create(pos, mass=2.5, density=1000.0)
    assert s.num_particles == n and s.dim == d
    assert s.mass.shape == (n,) and s.density.shape == (n,) and s.pressure.shape == (n,)
    assert s.velocity.shape == (n, d)
    for name in FLOAT_FIELDS:
        assert getattr(s, name).dtype == dtype, name
    assert torch.all(s.mass == 2.5) and torch.all(s.density == 1000.0)
    assert torch.all(s.velocity == 0) and torch.all(s.pressure == 0)
    assert s.kind.dtype == torch.int64 and torch.all(s.kind == int(ParticleKind.FLUID))
    assert torch.equal(s.particle_id, torch.arange(n))
    assert s.time == 0.0
    assert bool(s.is_fluid.all()) and not bool(s.is_wall.any())


def test_create_broadcast_scalar_is_a_real_tensor_not_a_view() -> None:
    """Scalars are expanded and cloned: writing to one entry (in a user's copy) touches only that entry."""
    s = ParticleState.create(torch.zeros(3, 2, dtype=F64), mass=1.0, density=2.0)
    assert s.mass.is_contiguous() and s.mass.stride() == (1,)
    m = s.mass
    m[0] = 7.0
    assert m.tolist() == [7.0, 1.0, 1.0]


def test_create_converts_given_tensors_to_position_dtype() -> None:
    n = 4
    pos = torch.rand(n, 2, dtype=F64)
    s = ParticleState.create(
        pos,
        mass=torch.ones(n, dtype=F32),
        density=torch.full((n,), 3.0, dtype=F32),
        velocity=torch.ones(n, 2, dtype=F32),
        pressure=torch.arange(n, dtype=F32),
        kind=torch.tensor([0, 1, 2, 0], dtype=torch.int32),
        time=1.5,
    )
    for name in FLOAT_FIELDS:
        assert getattr(s, name).dtype == F64, name
    assert s.kind.dtype == torch.int64
    assert s.kind.tolist() == [0, 1, 2, 0]
    assert s.is_fluid.tolist() == [True, False, False, True]
    assert s.is_wall.tolist() == [False, True, True, False]
    assert s.time == 1.5
    assert torch.allclose(s.volume, torch.full((n,), 1.0 / 3.0, dtype=F64))


# ---------------------------------------------------------------------------------------------- validation


@pytest.mark.parametrize(
    "name, bad",
    [
        ("velocity", torch.zeros(4, 3, dtype=F64)),
        ("velocity", torch.zeros(4, dtype=F64)),
        ("mass", torch.ones(5, dtype=F64)),
        ("mass", torch.ones(4, 1, dtype=F64)),
        ("density", torch.ones(3, dtype=F64)),
        ("pressure", torch.zeros(4, 2, dtype=F64)),
        ("kind", torch.zeros(3, dtype=torch.int64)),
        ("particle_id", torch.arange(5)),
    ],
)
def test_shape_errors_name_the_field(name: str, bad: torch.Tensor) -> None:
    fields = _fields()
    fields[name] = bad
    with pytest.raises(ValueError, match=rf"ParticleState\.{name}\b"):
        ParticleState(**fields)


@pytest.mark.parametrize(
    "name, bad",
    [
        ("velocity", torch.zeros(4, 2, dtype=F32)),
        ("mass", torch.ones(4, dtype=F32)),
        ("density", torch.ones(4, dtype=F32)),
        ("pressure", torch.zeros(4, dtype=F32)),
        ("kind", torch.zeros(4, dtype=torch.int32)),
        ("kind", torch.zeros(4, dtype=F64)),
        ("particle_id", torch.arange(4, dtype=torch.int32)),
    ],
)
def test_dtype_errors_name_the_field(name: str, bad: torch.Tensor) -> None:
    fields = _fields()
    fields[name] = bad
    with pytest.raises(ValueError, match=rf"ParticleState\.{name}\b"):
        ParticleState(**fields)


@pytest.mark.parametrize(
    "bad",
    [torch.zeros(4, dtype=F64), torch.zeros(4, 4, dtype=F64), torch.zeros(4, 2, 1, dtype=F64),
     torch.zeros(4, 2, dtype=torch.int64)],
    ids=["1d", "d=4", "3d-tensor", "integer"],
)
def test_position_errors_name_position(bad: torch.Tensor) -> None:
    fields = _fields()
    fields["position"] = bad
    with pytest.raises(ValueError, match=r"ParticleState\.position"):
        ParticleState(**fields)


# ---------------------------------------------------------------------------------------------- transforms


def test_replace_returns_a_new_validated_state() -> None:
    s = _state()
    new_velocity = torch.ones_like(s.velocity)
    r = s.replace(velocity=new_velocity, time=2.0)
    assert r is not s
    assert r.velocity is new_velocity and r.time == 2.0
    assert s.time == 0.25 and not torch.equal(s.velocity, new_velocity)  # the original is untouched
    for name in ("position", "mass", "density", "pressure", "kind", "particle_id"):
        assert getattr(r, name) is getattr(s, name), name  # unchanged fields are shared, not copied
    with pytest.raises(ValueError, match=r"ParticleState\.pressure"):
        s.replace(pressure=torch.zeros(s.num_particles + 1, dtype=F64))


def test_to_float32_converts_float_fields_only() -> None:
    s = _state()
    s32 = s.to(dtype=F32)
    for name in FLOAT_FIELDS:
        assert getattr(s32, name).dtype == F32, name
        assert torch.allclose(getattr(s32, name).double(), getattr(s, name), rtol=1e-6, atol=1e-6), name
    for name in INT_FIELDS:
        assert getattr(s32, name).dtype == torch.int64, name
        assert torch.equal(getattr(s32, name), getattr(s, name)), name
    assert s32.time == s.time
    # and back
    s64 = s32.to(dtype=F64)
    for name in FLOAT_FIELDS:
        assert getattr(s64, name).dtype == F64, name
    for name in INT_FIELDS:
        assert getattr(s64, name).dtype == torch.int64, name


def test_to_device_only_keeps_dtypes() -> None:
    s = _state()
    c = s.to(device="cpu")
    for name in TENSOR_FIELDS:
        assert getattr(c, name).dtype == getattr(s, name).dtype, name
        assert torch.equal(getattr(c, name), getattr(s, name)), name


def test_permute_and_in_id_order_round_trip() -> None:
    s = _state(n=9)
    order = torch.randperm(s.num_particles, generator=torch.Generator().manual_seed(3))
    p = s.permute(order)
    assert torch.equal(p.particle_id, order)  # particle_id travels with the rows
    for name in TENSOR_FIELDS:
        assert torch.equal(getattr(p, name), getattr(s, name)[order]), name
    back = p.in_id_order()
    for name in TENSOR_FIELDS:
        assert torch.equal(getattr(back, name), getattr(s, name)), name
    assert back.time == s.time
    # a second shuffle of an already shuffled state still restores id order
    again = p.permute(torch.randperm(s.num_particles, generator=torch.Generator().manual_seed(4))).in_id_order()
    for name in TENSOR_FIELDS:
        assert torch.equal(getattr(again, name), getattr(s, name)), name


def test_permute_rejects_wrong_length() -> None:
    s = _state(n=5)
    with pytest.raises(ValueError, match="order"):
        s.permute(torch.arange(4))


def test_state_is_frozen() -> None:
    s = _state()
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.position = torch.zeros_like(s.position)  # type: ignore[misc]
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.time = 1.0  # type: ignore[misc]


def test_select_by_mask_and_joined_restore_the_state() -> None:
    s = _state(n=9)
    mask = torch.tensor([True, False, True, True, False, False, True, False, True])
    taken, rest = s.select(mask), s.select(~mask)
    assert taken.particle_id.tolist() == [0, 2, 3, 6, 8]
    assert taken.time == s.time
    back = rest.joined(taken).in_id_order()
    for name in TENSOR_FIELDS:
        assert torch.equal(getattr(back, name), getattr(s, name)), name
    assert s.select(torch.tensor([4, 1])).particle_id.tolist() == [4, 1]


def test_select_and_joined_reject_mismatches() -> None:
    s = _state(n=5)
    with pytest.raises(ValueError, match="row mask"):
        s.select(torch.ones(4, dtype=torch.bool))
    with pytest.raises(ValueError, match="join"):
        s.joined(s.to(dtype=F32))
    with pytest.raises(ValueError, match="join"):
        s.joined(_state(n=3, d=3))


def test_the_fluid_mask_follows_the_kind_tensor():
    """``is_fluid`` is made once per ``kind`` tensor: the states ``replace`` derives share it, a new
    ``kind`` (or one changed in place) gets its own, and ``all_fluid`` and a pickled copy agree."""
    import pickle

    kind = torch.tensor([int(ParticleKind.FLUID), int(ParticleKind.WALL), int(ParticleKind.FLUID)])
    state = ParticleState.create(torch.zeros(3, 2, dtype=torch.float64), mass=1.0, density=1.0, kind=kind)
    mask = state.is_fluid
    assert mask.tolist() == [True, False, True] and state.is_fluid is mask and not state.all_fluid
    moved = state.replace(position=torch.ones(3, 2, dtype=torch.float64))
    assert moved.is_fluid is mask and not moved.all_fluid
    fluid_only = state.replace(kind=torch.zeros_like(state.kind) + int(ParticleKind.FLUID))
    assert fluid_only.is_fluid.all() and fluid_only.all_fluid
    state.kind[1] = int(ParticleKind.FLUID)  # in place: the next read sees it
    assert state.is_fluid.all() and state.all_fluid and not mask.all()
    copy = pickle.loads(pickle.dumps(state))
    assert "_fluid_mask" not in copy.__dict__ and copy.all_fluid and torch.equal(copy.is_fluid, state.is_fluid)
