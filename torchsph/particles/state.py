"""The tensors of one simulation: ``ParticleState``."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch
from torch import Tensor

from torchsph.particles.kinds import ParticleKind

__all__ = ["ParticleState"]

_FLOAT_FIELDS = ("position", "velocity", "mass", "density", "pressure")


@dataclass(frozen=True)
class ParticleState:
    """All particles of one simulation at one time.

    Attributes:
        position: ``[N, d]`` [m].
        velocity: ``[N, d]`` [m/s]; for walls the prescribed wall velocity.
        mass: ``[N]`` [kg] (per unit depth in 2D: [kg/m]).
        density: ``[N]`` [kg/m^3]; after an EISPH step, the intermediate density rho* of the
            continuity equation (the scheme itself resets rho to the rest density every step).
        pressure: ``[N]`` [Pa]; the explicit pressure of the last step (EISPH needs it: the new
            pressure is one Jacobi sweep from the previous one).
        kind: ``[N]`` int64 ``ParticleKind`` codes.
        particle_id: ``[N]`` int64 stable identity (the order rows are written in).
        time: simulated time [s]; for a batch whose scenes advance by their own time steps, a ``[B]``
            tensor of the scenes' times.
        batch: optional ``[N]`` int64 scene index when independent scenes are concatenated
            (``torchsph.integrate.batch.concatenate_states``); ``None`` for one scene.
    """

    position: Tensor
    velocity: Tensor
    mass: Tensor
    density: Tensor
    pressure: Tensor
    kind: Tensor
    particle_id: Tensor
    time: float | Tensor = 0.0
    batch: Tensor | None = None

    def __post_init__(self) -> None:
        pos = self.position
        if pos.dim() != 2 or pos.shape[1] not in (1, 2, 3):
            raise ValueError(f"ParticleState.position must be [N, d] with d in 1..3, got {tuple(pos.shape)}")
        if not pos.is_floating_point():
            raise ValueError(f"ParticleState.position must be floating point, got {pos.dtype}")
        n, d = pos.shape
        expected = {"velocity": (n, d), "mass": (n,), "density": (n,), "pressure": (n,), "kind": (n,),
                    "particle_id": (n,)}
        for name, shape in expected.items():
            value = getattr(self, name)
            if tuple(value.shape) != shape:
                raise ValueError(f"ParticleState.{name} must have shape {list(shape)}, got {list(value.shape)}")
        for name in _FLOAT_FIELDS[1:]:
            if getattr(self, name).dtype != pos.dtype:
                raise ValueError(f"ParticleState.{name} has dtype {getattr(self, name).dtype}, position {pos.dtype}")
        for name in ("kind", "particle_id"):
            if getattr(self, name).dtype != torch.int64:
                raise ValueError(f"ParticleState.{name} must be int64, got {getattr(self, name).dtype}")
        if self.batch is not None and (tuple(self.batch.shape) != (n,) or self.batch.dtype != torch.int64):
            raise ValueError(f"ParticleState.batch must be an int64 [N] = [{n}] scene index, got "
                             f"{self.batch.dtype} {list(self.batch.shape)}")

    # ------------------------------------------------------------------ construction

    @classmethod
    def create(
        cls,
        position: Tensor,
        *,
        mass: Tensor | float,
        density: Tensor | float,
        velocity: Tensor | None = None,
        pressure: Tensor | None = None,
        kind: Tensor | None = None,
        time: float = 0.0,
    ) -> "ParticleState":
        """Build a state; scalars broadcast, new tensors follow ``position``'s dtype and device."""
        n = position.shape[0]

        def per_particle(value: Tensor | float) -> Tensor:
            t = torch.as_tensor(value, dtype=position.dtype, device=position.device)
            return t.expand(n).clone() if t.dim() == 0 else t

        return cls(
            position=position,
            velocity=torch.zeros_like(position) if velocity is None else velocity.to(position),
            mass=per_particle(mass),
            density=per_particle(density),
            pressure=position.new_zeros(n) if pressure is None else pressure.to(position),
            kind=(torch.full((n,), int(ParticleKind.FLUID), dtype=torch.int64, device=position.device)
                  if kind is None else kind.to(device=position.device, dtype=torch.int64)),
            particle_id=torch.arange(n, device=position.device),
            time=time,
        )

    # ------------------------------------------------------------------ views

    @property
    def num_particles(self) -> int:
        return int(self.position.shape[0])

    @property
    def dim(self) -> int:
        return int(self.position.shape[1])

    @property
    def is_fluid(self) -> Tensor:
        """``[N]`` bool (read-only by convention: the mask is made once per ``kind`` tensor and shared
        by the states ``replace`` derives with the same ``kind``)."""
        if torch.compiler.is_compiling():
            return self.kind == int(ParticleKind.FLUID)
        cached = self.__dict__.get("_fluid_mask")
        kind = self.kind
        if cached is not None and cached[0] is kind and cached[1] == kind._version:
            return cached[2]
        mask = kind == int(ParticleKind.FLUID)
        object.__setattr__(self, "_fluid_mask", (kind, kind._version, mask))
        return mask

    @property
    def all_fluid(self) -> bool:
        """Whether every particle is a fluid one (no wall particle); one host sync per ``kind`` tensor."""
        if torch.compiler.is_compiling():
            return bool(self.is_fluid.all())
        mask = self.is_fluid
        cached = self.__dict__["_fluid_mask"]
        if len(cached) == 3:
            cached = (*cached, bool(mask.all()))
            object.__setattr__(self, "_fluid_mask", cached)
        return cached[3]

    @property
    def is_wall(self) -> Tensor:
        """``[N]`` bool: fixed and moving walls."""
        return self.kind != int(ParticleKind.FLUID)

    @property
    def volume(self) -> Tensor:
        """``[N]`` m/rho [m^d]."""
        return self.mass / self.density

    # ------------------------------------------------------------------ transforms

    def replace(self, **changes) -> "ParticleState":
        """A copy with some fields replaced (the dataclass is frozen)."""
        state = dataclasses.replace(self, **changes)
        cached = self.__dict__.get("_fluid_mask")
        if cached is not None and state.kind is cached[0]:
            object.__setattr__(state, "_fluid_mask", cached)
        return state

    def __getstate__(self) -> dict:
        # The cached fluid mask is derived data: not pickled.
        return {k: v for k, v in self.__dict__.items() if k != "_fluid_mask"}

    def to(self, device: torch.device | str | None = None, dtype: torch.dtype | None = None) -> "ParticleState":
        """Move every tensor to ``device``; convert the float fields only to ``dtype``."""
        changes = {}
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if not isinstance(value, Tensor):
                continue
            if f.name in _FLOAT_FIELDS:
                changes[f.name] = value.to(device=device, dtype=dtype)
            else:
                changes[f.name] = value.to(device=device)
        return self.replace(**changes)

    def permute(self, order: Tensor) -> "ParticleState":
        """Reorder particles by ``order`` ``[N]`` (a permutation); ``particle_id`` goes along."""
        if order.shape != (self.num_particles,):
            raise ValueError(f"order must have shape [{self.num_particles}], got {list(order.shape)}")
        return self.select(order)

    def select(self, rows: Tensor) -> "ParticleState":
        """The particles at ``rows`` (int64 indices, or an ``[N]`` bool mask), in that order;
        ``particle_id`` goes along."""
        if rows.dtype == torch.bool:
            if rows.shape != (self.num_particles,):
                raise ValueError(f"a row mask must have shape [{self.num_particles}], got {list(rows.shape)}")
            rows = rows.nonzero().squeeze(1)
        changes = {f.name: getattr(self, f.name).index_select(0, rows)
                   for f in dataclasses.fields(self) if f.name != "time" and isinstance(getattr(self, f.name), Tensor)}
        return self.replace(**changes)

    def joined(self, other: "ParticleState") -> "ParticleState":
        """This state's rows followed by ``other``'s (same dimension, dtype, device and batching); this
        state's time. ``particle_id`` is kept as it is: the two must not share ids."""
        if (other.dim, other.position.dtype, other.position.device) != (self.dim, self.position.dtype,
                                                                        self.position.device):
            raise ValueError(f"cannot join a {other.dim}D {other.position.dtype} state on {other.position.device} to "
                             f"a {self.dim}D {self.position.dtype} one on {self.position.device}")
        if (self.batch is None) != (other.batch is None):
            raise ValueError("cannot join a batched state to an unbatched one")
        changes = {f.name: torch.cat([getattr(self, f.name), getattr(other, f.name)])
                   for f in dataclasses.fields(self) if f.name != "time" and isinstance(getattr(self, f.name), Tensor)}
        return self.replace(**changes)

    def in_id_order(self) -> "ParticleState":
        """The state with rows sorted by ``particle_id``."""
        return self.permute(torch.argsort(self.particle_id))
