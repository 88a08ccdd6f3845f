"""``metadata.json`` of a LagrangeBench-layout dataset, and the statistics it carries.

:class:`DatasetMetadata` holds, as typed fields, every key the LagrangeBench library
reads from ``metadata.json`` (v0.2.0, found by grepping ``metadata["..."]``):

============================== ============================== ===========================================
key                            type                           used by LagrangeBench for
============================== ============================== ===========================================
``dim``                        int, 2 or 3                    model output size, kinetic energy
``dx``                         float [m]                      kinetic-energy mass ``dx**dim``
``dt``                         float [s], SPH *solver* step   frame interval ``dt * write_every``
``write_every``                int [steps]                    frame interval ``dt * write_every``
``default_connectivity_radius`` float [m]                     radius graph, feature normalisation
``bounds``                     ``[[lo, hi]] * dim`` [m]       box ``hi - lo``; wall-distance features
``periodic_boundary_conditions`` list of bools (2 or 3)       ``any()`` makes *every* axis periodic
``num_particles_max``          int                            neighbour-list size, matscipy padding
``vel_mean``, ``vel_std``      ``[dim]`` [m/frame]            input normalisation
``acc_mean``, ``acc_std``      ``[dim]`` [m/frame^2]          target normalisation
============================== ============================== ===========================================

plus the informational keys the jax-sph generator writes (``case``, ``solver``,
``density_evolution``, ``t_end``, ``viscosity``, ``p_bg_factor``, ``g_ext_magnitude``,
``artificial_alpha``, ``free_slip``, ``is_bc_trick``, ``sequence_length_train``,
``num_trajs_train``, ``sequence_length_test``, ``num_trajs_test``), an optional
``description``, ``sequence_length`` (frames − 1, the DeepMind/gns convention, so the
same file also satisfies those loaders) and this project's own provenance keys
(``scheme``, ``kernel``, ``rho0``, ``c0``, ``u_ref``, ``h_factor``, ``seeds``,
``failed_seeds``, ``statistics_splits``, ``recipe_overrides`` for a quick dataset that is
not its recipe's, e.g. ``{"trajectories": 3, "resolution": 16, "t_end": 0.2}``, ``trajectory``
saying what one trajectory is, and ``chains`` for a time-split dataset of independent long runs).
LagrangeBench ignores keys it does not read, so the extras are harmless.

Statistics convention (LagrangeBench ``data_gen/lagrangebench_data/gen_dataset.py``, jax-sph
``scripts/dataset_gen.py``, both ``compute_statistics_h5``): velocities ``v = disp(x[t+1], x[t])``
and accelerations ``a = v[t+1] - v[t]`` are **per-frame** finite differences of positions
(m/frame and m/frame^2, *not* divided by ``dt * write_every``), minimum-image when periodic,
over **fluid** particles (type 0) only.  The mean is the average over trajectories of each
trajectory's mean over (frames, particles) -- every trajectory weighs the same, whatever its
length or particle count; it is not the pooled mean over all frames -- and the std is the square
root of the average over trajectories of each trajectory's mean squared deviation from that
global mean.  Any std below 1e-7 becomes 1.

Which trajectories (``statistics_splits``, written to ``metadata.json``): by default the
**training split only**, so the normalisation never saw a validation or test frame
(``[dataset] statistics = "train"``, as a later LagrangeBench-style generator does).  The
published LagrangeBench datasets pooled **all three splits** (both scripts above loop over
``["train", "valid", "test"]``); ``statistics = "all"`` reproduces that.  A time-split dataset has
one trajectory per split, so ``"train"`` means the training frame range.  LagrangeBench reads
``metadata.json`` with ``json`` and picks the keys it needs, so the extra key is harmless; a file
without it (written before the key existed) used ``"all"``.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import torch
from torch import Tensor

from torchsph.checks import require
from torchsph.trajectory.atomic import atomic_write_text
from torchsph.datasets._fields import (
    as_list as _as_list,
    json_object,
    normalise_fields,
    to_bool,
    to_bool_tuple,
    to_bounds,
    to_float,
    to_float_tuple,
    to_int,
    to_int_tuple,
    to_pairs,
    to_str,
)
from torchsph.datasets.frames import frame_velocities

__all__ = [
    "DatasetMetadata",
    "FrameStatistics",
    "LAGRANGEBENCH_READ_KEYS",
    "frame_statistics",
    "default_connectivity_radius",
    "lagrangebench_directory_name",
    "read_metadata",
    "write_metadata",
    "METADATA_FILENAME",
    "STATISTICS_DESCRIPTION",
    "STATISTICS_RULES",
    "SPLITS",
    "statistics_splits",
    "statistics_description",
]

METADATA_FILENAME = "metadata.json"

#: The fixed split names; LagrangeBench opens ``<dataset>/<split>.h5``.
SPLITS: tuple[str, ...] = ("train", "valid", "test")

#: The statistics rules a recipe names (``[dataset] statistics``) and the splits each pools.
STATISTICS_RULES: dict[str, tuple[str, ...]] = {"train": ("train",), "all": SPLITS}

#: The keys the LagrangeBench library itself reads; all must be present in a file.
LAGRANGEBENCH_READ_KEYS: tuple[str, ...] = (
    "dim",
    "dx",
    "dt",
    "write_every",
    "default_connectivity_radius",
    "bounds",
    "periodic_boundary_conditions",
    "num_particles_max",
    "vel_mean",
    "vel_std",
    "acc_mean",
    "acc_std",
)

#: Key order in the written file: jax-sph's generator order, then ours.
_KEY_ORDER: tuple[str, ...] = (
    "case",
    "solver",
    "density_evolution",
    "dim",
    "dx",
    "dt",
    "t_end",
    "viscosity",
    "p_bg_factor",
    "g_ext_magnitude",
    "artificial_alpha",
    "free_slip",
    "write_every",
    "is_bc_trick",
    "sequence_length_train",
    "num_trajs_train",
    "sequence_length_test",
    "num_trajs_test",
    "num_particles_max",
    "periodic_boundary_conditions",
    "bounds",
    "default_connectivity_radius",
    "vel_mean",
    "vel_std",
    "acc_mean",
    "acc_std",
    "statistics_splits",
    "sequence_length",
    "description",
    "scheme",
    "kernel",
    "rho0",
    "c0",
    "u_ref",
    "h_factor",
    "seeds",
    "failed_seeds",
    "recipe_overrides",
    "trajectory",
    "chains",
)

def statistics_description(splits: Sequence[str] = ("train",)) -> str:
    """The default ``description``: units and the statistics convention over ``splits``."""
    names = statistics_splits(splits)
    which = names[0] + " split" if len(names) == 1 else ", ".join(names[:-1]) + f" and {names[-1]} splits"
    return (
        "position: float32 [T, N, d] in m. vel_mean/vel_std and acc_mean/acc_std are per-frame finite "
        "differences of positions (v = disp(x[t+1], x[t]) in m/frame, a = v[t+1] - v[t] in m/frame^2; "
        "not divided by dt*write_every), minimum-image when periodic, over fluid particles (type 0) of "
        f"the {which} (statistics_splits): mean = average over "
        "trajectories of the per-trajectory mean; std = sqrt of the average over trajectories of the "
        "per-trajectory mean squared deviation from that mean; std < 1e-7 set to 1."
    )


#: The ``description`` of files written before ``statistics_splits`` existed (all splits pooled).
_UNSPLIT_DESCRIPTION = (
    "position: float32 [T, N, d] in m. vel_mean/vel_std and acc_mean/acc_std are per-frame finite "
    "differences of positions (v = disp(x[t+1], x[t]) in m/frame, a = v[t+1] - v[t] in m/frame^2; "
    "not divided by dt*write_every), minimum-image when periodic, over fluid particles (type 0) of "
    "train, valid and test: mean = average over trajectories of the per-trajectory mean; std = sqrt of "
    "the average over trajectories of the per-trajectory mean squared deviation from that mean; "
    "std < 1e-7 set to 1."
)


def is_default_description(text: str | None) -> bool:
    """Whether ``text`` is a description this module wrote (for any rule), so a restatement may replace it."""
    return text is None or text == _UNSPLIT_DESCRIPTION or any(
        text == statistics_description(splits) for splits in STATISTICS_RULES.values())


def statistics_splits(rule: str | Sequence[str]) -> tuple[str, ...]:
    """The splits a statistics rule pools: ``"train"``, ``"all"`` or split names (in split order).

    Raises:
        ValueError: an unknown rule, an unknown or repeated split, or none.
    """
    if isinstance(rule, str):
        if rule not in STATISTICS_RULES:
            raise ValueError(f"statistics must be one of {', '.join(repr(r) for r in STATISTICS_RULES)} "
                             f"(or a list of splits), got {rule!r}")
        return STATISTICS_RULES[rule]
    names = _as_list("statistics_splits", rule)
    require(len(names) > 0 and all(n in SPLITS for n in names) and len(set(names)) == len(names),
            "statistics_splits", f"a non-empty list of distinct splits from {list(SPLITS)}", rule)
    return tuple(n for n in SPLITS if n in names)


def statistics_rule(splits: Sequence[str] | None) -> str:
    """The rule name of ``splits`` (``"train"``, ``"all"``, else the names joined by ``+``); ``None``
    (a file from before the key) pooled all splits."""
    splits = SPLITS if splits is None else tuple(splits)
    for name, members in STATISTICS_RULES.items():
        if splits == members:
            return name
    return "+".join(splits)


#: Written as the default ``description`` so a reader of the file knows the units and the rule.
STATISTICS_DESCRIPTION = statistics_description(("train",))

#: jax-sph's LagrangeBench generator replaces a std below this by 1 (a constant component).
_MIN_STD = 1e-7


_CONVERTERS: dict[str, Callable[[str, Any], Any]] = {
    "dim": to_int,
    "dx": to_float,
    "dt": to_float,
    "write_every": to_int,
    "bounds": to_bounds,
    "default_connectivity_radius": to_float,
    "periodic_boundary_conditions": to_bool_tuple,
    "num_particles_max": to_int,
    "vel_mean": to_float_tuple,
    "vel_std": to_float_tuple,
    "acc_mean": to_float_tuple,
    "acc_std": to_float_tuple,
    "case": to_str,
    "solver": to_str,
    "density_evolution": to_bool,
    "t_end": to_float,
    "viscosity": to_float,
    "p_bg_factor": to_float,
    "g_ext_magnitude": to_float,
    "artificial_alpha": to_float,
    "free_slip": to_bool,
    "is_bc_trick": to_bool,
    "sequence_length_train": to_int,
    "num_trajs_train": to_int,
    "sequence_length_test": to_int,
    "num_trajs_test": to_int,
    "sequence_length": to_int,
    "description": to_str,
    "scheme": to_str,
    "kernel": to_str,
    "rho0": to_float,
    "c0": to_float,
    "u_ref": to_float,
    "h_factor": to_float,
    "seeds": to_int_tuple,
    "failed_seeds": to_int_tuple,
    "statistics_splits": lambda label, value: _checked_splits(label, value),
    "recipe_overrides": to_pairs,
    "trajectory": to_str,
    "chains": to_int,
}


def _checked_splits(label: str, value: Any) -> tuple[str, ...]:
    names = _as_list(label, value)
    require(len(names) > 0 and all(isinstance(n, str) and n in SPLITS for n in names)
            and len(set(names)) == len(names), label, f"a non-empty list of distinct splits from {list(SPLITS)}",
            value)
    return tuple(n for n in SPLITS if n in names)


# ---------------------------------------------------------------- the dataclass


@dataclass(frozen=True)
class FrameStatistics:
    """Normalisation statistics in per-frame units, fluid particles only (see module docstring).

    Attributes:
        vel_mean: [d] mean velocity [m/frame].
        vel_std: [d] velocity std [m/frame]; 1.0 where the raw std was below 1e-7.
        acc_mean: [d] mean acceleration [m/frame^2].
        acc_std: [d] acceleration std [m/frame^2]; 1.0 where the raw std was below 1e-7.
    """

    vel_mean: tuple[float, ...]
    vel_std: tuple[float, ...]
    acc_mean: tuple[float, ...]
    acc_std: tuple[float, ...]


@dataclass(frozen=True)
class DatasetMetadata:
    """The contents of a LagrangeBench ``metadata.json``, typed and validated.

    Fields left ``None`` are simply not written.  ``num_particles_max`` and the four
    statistics are *derived* from the trajectories; :class:`LagrangeBenchWriter
    <torchsph.datasets.lagrangebench.LagrangeBenchWriter>` fills them in (always
    recomputing them from the written files) so they may be ``None`` while a
    dataset is being written, but :meth:`to_json` refuses to write a file without
    them because LagrangeBench would fail on it.

    Args:
        dim: Spatial dimension d, 2 or 3.
        dx: Initial particle spacing [m] (> 0).
        dt: SPH solver time step [s] (> 0); **not** the frame interval.
        write_every: Solver steps between stored frames (>= 1); the frame interval
            is ``dt * write_every`` [s].
        bounds: ``[[lo, hi]] * dim`` [m], ``lo < hi``.  For a periodic dataset every
            ``lo`` must be 0, because LagrangeBench wraps positions into ``[0, L)``.
        default_connectivity_radius: Graph radius [m] (> 0); see
            :func:`default_connectivity_radius` for jax-sph's ``1.45 dx`` rule.
        periodic_boundary_conditions: Per-axis flags, length ``dim`` or 3 (jax-sph
            writes 3 even in 2D).  LagrangeBench makes every axis periodic if any
            flag is true, so mixed flags draw a warning.
        num_particles_max: Largest N over all trajectories of all splits (>= 1).
        vel_mean, vel_std, acc_mean, acc_std: [dim] statistics in m/frame and
            m/frame^2 (stds > 0); see :func:`frame_statistics`.
        case, solver, density_evolution, t_end [s], viscosity [m^2/s, rho0 = 1],
            p_bg_factor, g_ext_magnitude [m/s^2], artificial_alpha, free_slip,
            is_bc_trick, sequence_length_train, num_trajs_train,
            sequence_length_test, num_trajs_test: jax-sph's informational keys.
        sequence_length: Frames − 1 (DeepMind/gns convention).
        description: Free text; the writer puts the statistics convention here.
        scheme, kernel, rho0 [kg/m^3], c0 [m/s], u_ref [m/s], h_factor, seeds:
            this project's provenance keys.
        failed_seeds: seeds whose run blew up and was left out (``torchsph dataset``).
        statistics_splits: the splits the four statistics were computed over, in split order
            (``("train",)`` by default; all three as the published LagrangeBench datasets).
            ``None`` in a file written before the key: all three.
        recipe_overrides: what a quick dataset changed of its recipe (``torchsph dataset
            --trajectories/--resolution/--t-end/--dtype``) as ``(key, value)`` pairs, written as a
            JSON object; absent for the recipe's own dataset.
        trajectory: what one trajectory (one group of a split file) is: a run per seed, or a
            chain's frame range of a time-split recipe (``torchsph dataset``).
        chains: the independent long runs of a time-split recipe, each one trajectory in every split.

    Raises:
        ValueError: On a wrong type or a value outside the allowed range; the
            message names the field.
    """

    dim: int
    dx: float
    dt: float
    write_every: int
    bounds: tuple[tuple[float, float], ...]
    default_connectivity_radius: float
    periodic_boundary_conditions: tuple[bool, ...]
    num_particles_max: int | None = None
    vel_mean: tuple[float, ...] | None = None
    vel_std: tuple[float, ...] | None = None
    acc_mean: tuple[float, ...] | None = None
    acc_std: tuple[float, ...] | None = None
    case: str | None = None
    solver: str | None = None
    density_evolution: bool | None = None
    t_end: float | None = None
    viscosity: float | None = None
    p_bg_factor: float | None = None
    g_ext_magnitude: float | None = None
    artificial_alpha: float | None = None
    free_slip: bool | None = None
    is_bc_trick: bool | None = None
    sequence_length_train: int | None = None
    num_trajs_train: int | None = None
    sequence_length_test: int | None = None
    num_trajs_test: int | None = None
    sequence_length: int | None = None
    description: str | None = None
    scheme: str | None = None
    kernel: str | None = None
    rho0: float | None = None
    c0: float | None = None
    u_ref: float | None = None
    h_factor: float | None = None
    seeds: tuple[int, ...] | None = None
    failed_seeds: tuple[int, ...] | None = None
    statistics_splits: tuple[str, ...] | None = None
    recipe_overrides: tuple[tuple[str, Any], ...] | None = None
    trajectory: str | None = None
    chains: int | None = None

    def __post_init__(self) -> None:
        # Normalise first (lists -> tuples, numpy scalars -> Python), so the frozen
        # instance is hashable and compares equal to one read back from JSON.
        normalise_fields(self, _CONVERTERS)
        self._validate()

    def _validate(self) -> None:
        dim = self.dim
        require(dim in (2, 3), "DatasetMetadata.dim", "2 or 3", dim)
        require(self.dx > 0, "DatasetMetadata.dx", "> 0 [m]", self.dx)
        require(self.dt > 0, "DatasetMetadata.dt", "> 0 [s]", self.dt)
        require(self.write_every >= 1, "DatasetMetadata.write_every", ">= 1", self.write_every)
        require(len(self.bounds) == dim, "DatasetMetadata.bounds", f"a list of dim = {dim} [lo, hi] pairs", self.bounds)
        for axis, (lo, hi) in enumerate(self.bounds):
            require(lo < hi, f"DatasetMetadata.bounds[{axis}]", "[lo, hi] with lo < hi", [lo, hi])
        require(
            self.default_connectivity_radius > 0,
            "DatasetMetadata.default_connectivity_radius",
            "> 0 [m]",
            self.default_connectivity_radius,
        )
        pbc = self.periodic_boundary_conditions
        allowed_len = (3,) if dim == 3 else (2, 3)
        require(len(pbc) in allowed_len, "DatasetMetadata.periodic_boundary_conditions",
                f"a list of {allowed_len} bools", pbc)
        if any(pbc):
            lows = [lo for lo, _ in self.bounds]
            require(
                all(lo == 0.0 for lo in lows),
                "DatasetMetadata.bounds",
                "[[0, L], ...] (every lower bound 0) for a periodic dataset, because LagrangeBench "
                "wraps positions into [0, L)",
                self.bounds,
            )
            if not all(pbc[:dim]):
                warnings.warn(
                    f"periodic_boundary_conditions={list(pbc)} is mixed; LagrangeBench treats every axis "
                    "as periodic when any flag is true",
                    stacklevel=3,
                )
        if self.chains is not None:
            require(self.chains >= 1, "DatasetMetadata.chains", ">= 1", self.chains)
        if self.num_particles_max is not None:
            require(self.num_particles_max >= 1, "DatasetMetadata.num_particles_max", ">= 1", self.num_particles_max)
        for name in ("vel_mean", "vel_std", "acc_mean", "acc_std"):
            value = getattr(self, name)
            if value is not None:
                require(len(value) == dim, f"DatasetMetadata.{name}", f"a list of dim = {dim} numbers", value)
        for name in ("vel_std", "acc_std"):
            value = getattr(self, name)
            if value is not None:
                require(all(v > 0 for v in value), f"DatasetMetadata.{name}", "> 0 in every component", value)
        for name in ("sequence_length_train", "sequence_length_test", "sequence_length"):
            value = getattr(self, name)
            if value is not None:
                require(value >= 1, f"DatasetMetadata.{name}", ">= 1", value)
        for name in ("num_trajs_train", "num_trajs_test"):
            value = getattr(self, name)
            if value is not None:
                require(value >= 0, f"DatasetMetadata.{name}", ">= 0", value)
        for name in ("t_end", "viscosity", "p_bg_factor", "artificial_alpha"):
            value = getattr(self, name)
            if value is not None:
                require(value >= 0, f"DatasetMetadata.{name}", ">= 0", value)
        for name in ("rho0", "c0", "u_ref", "h_factor"):
            value = getattr(self, name)
            if value is not None:
                require(value > 0, f"DatasetMetadata.{name}", "> 0", value)

    # ------------------------------------------------------------ derived values

    @property
    def frame_dt(self) -> float:
        """Time between stored frames, ``dt * write_every`` [s]."""
        return self.dt * self.write_every

    @property
    def box(self) -> tuple[float, ...]:
        """Box lengths ``hi - lo`` per axis [m]."""
        return tuple(hi - lo for lo, hi in self.bounds)

    @property
    def periodic_box(self) -> tuple[float, ...] | None:
        """Box lengths [m] if the dataset is periodic (LagrangeBench: ``any(pbc)``), else ``None``."""
        return self.box if any(self.periodic_boundary_conditions) else None

    def missing_lagrangebench_keys(self) -> tuple[str, ...]:
        """LagrangeBench-read keys that are still ``None`` (derived ones not yet computed)."""
        return tuple(k for k in LAGRANGEBENCH_READ_KEYS if getattr(self, k) is None)

    def with_statistics(self, statistics: FrameStatistics) -> "DatasetMetadata":
        """A copy with ``vel_mean``, ``vel_std``, ``acc_mean`` and ``acc_std`` replaced."""
        return dataclasses.replace(
            self,
            vel_mean=statistics.vel_mean,
            vel_std=statistics.vel_std,
            acc_mean=statistics.acc_mean,
            acc_std=statistics.acc_std,
        )

    # ------------------------------------------------------------ JSON

    def to_dict(self) -> dict[str, Any]:
        """The JSON object as plain Python values, in jax-sph's key order, ``None`` fields omitted."""
        return json_object(self, _KEY_ORDER)

    def to_json(self) -> str:
        """Serialise to ``metadata.json`` text.

        Raises:
            ValueError: If a key LagrangeBench reads is still ``None``.
        """
        missing = self.missing_lagrangebench_keys()
        if missing:
            raise ValueError(
                f"DatasetMetadata is missing {list(missing)}, which LagrangeBench reads; compute them "
                "first (LagrangeBenchWriter.finalize fills num_particles_max and the statistics)"
            )
        return json.dumps(self.to_dict(), indent=2) + "\n"

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "DatasetMetadata":
        """Build from a parsed JSON object; see :meth:`from_json`."""
        if not isinstance(data, dict):
            raise ValueError(f"metadata.json must hold a JSON object, got {type(data).__name__}")
        valid = set(_KEY_ORDER)
        unknown = sorted(set(data) - valid)
        if unknown:
            raise ValueError(f"unknown metadata key(s) {unknown}; valid keys are {list(_KEY_ORDER)}")
        missing = [k for k in LAGRANGEBENCH_READ_KEYS if data.get(k) is None]
        if missing:
            raise ValueError(
                f"missing metadata key(s) {missing}; LagrangeBench requires {list(LAGRANGEBENCH_READ_KEYS)}"
            )
        return cls(**{k: v for k, v in data.items() if v is not None})

    @classmethod
    def from_json(cls, text: str) -> "DatasetMetadata":
        """Parse ``metadata.json`` text.

        Raises:
            ValueError: On invalid JSON, an unknown key (the message lists the valid
                keys), a missing LagrangeBench key, or an invalid value.
        """
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ValueError(f"metadata.json is not valid JSON: {exc}") from exc
        return cls.from_dict(data)


def read_metadata(directory: str | os.PathLike[str]) -> DatasetMetadata:
    """Read ``<directory>/metadata.json``."""
    path = Path(directory) / METADATA_FILENAME
    return DatasetMetadata.from_json(path.read_text(encoding="utf-8"))


def write_metadata(directory: str | os.PathLike[str], metadata: DatasetMetadata) -> Path:
    """Write ``<directory>/metadata.json`` atomically and return its path."""
    path = Path(directory) / METADATA_FILENAME
    atomic_write_text(path, metadata.to_json())
    return path


# ---------------------------------------------------------------- derived keys


def default_connectivity_radius(dx: float, factor: float = 1.45) -> float:
    """jax-sph's default graph radius: ``1.45 dx`` rounded to 2 significant digits [m].

    Reproduces ``np.format_float_positional(1.45 * dx, precision=2, unique=False,
    fractional=False, trim="k")``: 0.029 for dx = 0.02, 0.036 for 0.025, 0.072 for
    0.05, 0.06 for 1/24 and 0.46 for 2π/20.
    """
    if not (math.isfinite(dx) and dx > 0):
        raise ValueError(f"dx must be > 0 and finite, got {dx!r}")
    text = np.format_float_positional(factor * dx, precision=2, unique=False, fractional=False, trim="k")
    return float(text)


def lagrangebench_directory_name(
    *, dim: int, case: str, num_particles_max: int, num_train_frames: int, write_every: int
) -> str:
    """LagrangeBench's directory name ``{2D|3D}_{ABC}_{num_particles_max}_{N}kevery{write_every}``.

    ``N`` is the number of training frames in thousands, which the official archives
    round to one significant digit (100 x 126 frames -> ``10k``, 20001 -> ``20k``,
    9999 -> ``10k``; this rule is inferred from the archive names); below 1000 frames
    the plain count is used.  The name is informational except for the
    ``{2D|3D}_{ABC}`` prefix, from which LagrangeBench infers the dataset name
    (``2D_TGV`` -> ``tgv2d``).

    Raises:
        ValueError: If ``case`` is not exactly three capital letters or a count is < 1.
    """
    if dim not in (2, 3):
        raise ValueError(f"dim must be 2 or 3, got {dim!r}")
    if not (len(case) == 3 and case.isascii() and case.isalpha() and case.isupper()):
        raise ValueError(f"case must be exactly three capital letters (e.g. 'TGV'), got {case!r}")
    for name, value in (("num_particles_max", num_particles_max), ("num_train_frames", num_train_frames),
                        ("write_every", write_every)):
        if value < 1:
            raise ValueError(f"{name} must be >= 1, got {value!r}")
    if num_train_frames >= 1000:
        thousands = num_train_frames / 1000.0
        magnitude = 10 ** math.floor(math.log10(thousands))
        frames = f"{int(round(thousands / magnitude) * magnitude)}k"
    else:
        frames = str(num_train_frames)
    return f"{dim}D_{case}_{num_particles_max}_{frames}every{write_every}"


# ---------------------------------------------------------------- statistics


def _fluid_block(position: Any, start: int, stop: int, fluid: np.ndarray) -> Tensor:
    """Frames ``[start, stop)`` of the fluid particles as float64 [t, N_fluid, d]."""
    block = position[start:stop]  # numpy, torch and h5py datasets all slice lazily here
    if isinstance(block, Tensor):
        block = block.detach().cpu().numpy()
    block = np.asarray(block)[:, fluid]
    return torch.from_numpy(np.ascontiguousarray(block, dtype=np.float64))


def _trajectory_moments(
    position: Any,
    fluid: np.ndarray,
    periodic_box: Sequence[float] | None,
    centre: tuple[Tensor, Tensor] | None,
    frames_per_chunk: int,
) -> tuple[Tensor, Tensor]:
    """Per-trajectory mean of (vel, acc), or of squared deviations from ``centre``.

    Reads ``frames_per_chunk + 2`` frames at a time so a 20001-frame trajectory never
    has to sit in memory in float64.
    """
    num_frames = int(position.shape[0])
    vel_sum = acc_sum = None
    vel_count = acc_count = 0
    for start in range(0, num_frames - 1, frames_per_chunk):
        vel_stop = min(start + frames_per_chunk, num_frames - 1)  # velocity indices [start, vel_stop)
        acc_stop = min(start + frames_per_chunk, num_frames - 2)  # acceleration indices [start, acc_stop)
        frames = _fluid_block(position, start, min(start + frames_per_chunk + 2, num_frames), fluid)
        velocity = frame_velocities(frames, periodic_box)
        vel = velocity[: vel_stop - start]
        acc = (velocity[1:] - velocity[:-1])[: max(acc_stop - start, 0)]
        if centre is not None:
            vel = (vel - centre[0]) ** 2
            acc = (acc - centre[1]) ** 2
        vs, as_ = vel.sum(dim=(0, 1)), acc.sum(dim=(0, 1))
        vel_sum = vs if vel_sum is None else vel_sum + vs
        acc_sum = as_ if acc_sum is None else acc_sum + as_
        vel_count += vel.shape[0] * vel.shape[1]
        acc_count += acc.shape[0] * acc.shape[1]
    assert vel_sum is not None and acc_sum is not None
    return vel_sum / vel_count, acc_sum / acc_count


def frame_statistics(
    trajectories: Sequence[tuple[Any, Any]],
    *,
    periodic_box: Sequence[float] | None = None,
    fluid_type: int = 0,
    frames_per_chunk: int = 1024,
) -> FrameStatistics:
    """LagrangeBench's normalisation statistics over fluid particles, in per-frame units.

    Two passes, exactly as jax-sph's ``compute_statistics_h5``: the first averages each
    trajectory's mean velocity and acceleration over trajectories; the second does
    the same for the squared deviations from those global means, and takes the square
    root.  Every trajectory weighs the same, whatever its length or particle count.
    Any std below 1e-7 is replaced by 1.0 (a component that never varies, such as
    ``acc`` of a uniform translation, must not blow up the normalisation).

    Arithmetic is float64 on the positions as given (the writer passes the float32
    values on disk); jax-sph's JAX run used float32, so the two agree to about 1e-6
    relative.

    Args:
        trajectories: Sequence of ``(position [T, N, d], particle_type [N])`` pairs
            of the pooled splits; positions in m, T >= 3.  ``position`` may be a numpy
            array, a tensor or an h5py dataset (read in chunks of frames).
        periodic_box: Box lengths [d] [m] for minimum-image differences, or ``None``.
        fluid_type: The ``particle_type`` code of fluid particles (0 in LagrangeBench).
        frames_per_chunk: Frames read at a time (memory bound, not a result knob).

    Returns:
        The statistics, each a ``[d]`` tuple.

    Raises:
        ValueError: If there are no trajectories, a trajectory has T < 3, no fluid
            particles, or mismatched shapes.
    """
    if len(trajectories) == 0:
        raise ValueError("frame_statistics needs at least one trajectory, got none")
    if frames_per_chunk < 1:
        raise ValueError(f"frames_per_chunk must be >= 1, got {frames_per_chunk!r}")

    fluid_masks = []
    for index in range(len(trajectories)):
        position, particle_type = trajectories[index]
        ptype = np.asarray(particle_type.detach().cpu() if isinstance(particle_type, Tensor) else particle_type)
        shape = tuple(position.shape)
        if len(shape) != 3 or ptype.shape != (shape[1],):
            raise ValueError(
                f"trajectory {index}: position must be [T, N, d] and particle_type [N], got {shape} and "
                f"{ptype.shape}"
            )
        if shape[0] < 3:
            raise ValueError(f"trajectory {index}: needs T >= 3 frames for an acceleration, got T = {shape[0]}")
        fluid = ptype == fluid_type
        if not fluid.any():
            raise ValueError(f"trajectory {index}: has no fluid particles (particle_type == {fluid_type})")
        fluid_masks.append(fluid)

    def average(centre: tuple[Tensor, Tensor] | None) -> tuple[Tensor, Tensor]:
        vel_parts, acc_parts = [], []
        for index, fluid in enumerate(fluid_masks):
            position, _ = trajectories[index]
            vel, acc = _trajectory_moments(position, fluid, periodic_box, centre, frames_per_chunk)
            vel_parts.append(vel)
            acc_parts.append(acc)
        return torch.stack(vel_parts).mean(dim=0), torch.stack(acc_parts).mean(dim=0)

    vel_mean, acc_mean = average(None)
    vel_var, acc_var = average((vel_mean, acc_mean))
    vel_std, acc_std = vel_var.sqrt(), acc_var.sqrt()
    one = torch.ones_like(vel_std)
    vel_std = torch.where(vel_std < _MIN_STD, one, vel_std)
    acc_std = torch.where(acc_std < _MIN_STD, one, acc_std)
    return FrameStatistics(
        vel_mean=tuple(vel_mean.tolist()),
        vel_std=tuple(vel_std.tolist()),
        acc_mean=tuple(acc_mean.tolist()),
        acc_std=tuple(acc_std.tolist()),
    )
