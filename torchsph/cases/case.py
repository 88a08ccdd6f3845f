"""``Case``: everything torchsph knows about one kind of scene, in one typed record.

Each case file (``torchsph/cases/<name>.py``) defines its config dataclass, its builder and the
parts it has (a validation metric, a validation plot, a picture after a run, a dataset export),
and one ``Case`` naming them; ``torchsph.cases.CASES`` lists the cases in one table.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Protocol, Sequence

import torch
from torch import Tensor

from torchsph.datasets.export import CaseExport
from torchsph.trajectory import Frame
from torchsph.scene.scene import Scene

__all__ = ["Case", "Builder"]


class Builder(Protocol):
    """``build(config, *, device=None, dtype=None) -> Scene``: every tensor of the scene on ``device``
    (default CPU) in ``dtype`` (default the config's ``solver.dtype``)."""

    def __call__(self, config: object, *, device: torch.device | str | None = None,
                 dtype: torch.dtype | None = None) -> Scene: ...


@dataclass(frozen=True)
class Case:
    """One case.

    Attributes:
        name: the scene name (``scene = "..."`` of a scene file, ``torchsph run NAME``).
        config: its typed config class (a frozen dataclass whose class variable ``SCENE`` is ``name``;
            ``config()`` is the default scene).
        build: ``build(config, *, device=None, dtype=None) -> Scene``.
        metrics: ``metrics(scene, frames) -> dict`` of the validation figures of a run (frames in time
            order, rows in particle_id order); ``None``: the case has no reference.
        plot: ``plot(scene, run, out, *, size, dpi) -> Path``: the validation curve of a run file
            against the reference, as a PNG; ``None``: no validation plot.
        pictures: ``pictures(scene, frames, path)``: further PNGs beside a run file ``path`` that
            ``torchsph.run`` writes (the dam break's front); ``None``: the frame picture only.
        export: ``export(scene) -> CaseExport``: how the scene is written as a LagrangeBench dataset;
            ``None``: no dataset can be made of it.
        initial_fields: ``initial_fields(scene, fluid_position [F, d]) -> (velocity [F, d], pressure [F])``
            of the initial condition at moved (jittered) fluid positions, for dataset seeds; ``None``:
            the scene starts at rest at its lattice's uniform pressure.
        reference: ``reference()``: the measured or tabulated data the metric compares with, read from
            the shipped CSV (``torchsph/data``); ``None``: an analytic reference or none.
    """

    name: str
    config: type
    build: Builder
    metrics: Callable[[Scene, Sequence[Frame]], dict] | None = None
    plot: Callable[..., Path] | None = None
    pictures: Callable[[Scene, Sequence[Frame], Path], None] | None = None
    export: Callable[[Scene], CaseExport] | None = None
    initial_fields: Callable[[Scene, Tensor], tuple[Tensor, Tensor]] | None = None
    reference: Callable[[], object] | None = None

    def __post_init__(self) -> None:
        if getattr(self.config, "SCENE", None) != self.name:
            raise ValueError(f"case {self.name!r}: its config class {self.config.__name__} must say "
                             f"SCENE = {self.name!r}, got {getattr(self.config, 'SCENE', None)!r}")

