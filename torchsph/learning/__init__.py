"""Learning hooks: differentiable rollouts, tensor parameters, frame-unit wrappers.

* ``rollout`` (checkpointed, truncated backprop) with ``rebuild_pairs`` / ``fixed_pairs``;
* ``PhysicalParameters`` (tensor viscosity, gravity, rest density, smoothing length) for
  ``EISPHStep(..., physical_parameters=...)``;
* ``FrameUnits``, ``PerFrameAcceleration``, ``FrameStep``: LagrangeBench's "dt = 1 per frame"
  convention mapped to the SI state.

The step's other hooks (``learned_acceleration``, ``pressure_stage``, forward hooks on every stage)
live on ``torchsph.eisph.EISPHStep``.
"""

from torchsph.eisph.parameters import PARAMETER_NAMES, PhysicalParameters, ScaledKernel
from torchsph.eisph.stages import ExplicitPressure, PressureInputs, PressureStage
from torchsph.learning.frames import FrameStep, FrameStepResult, FrameUnits, PerFrameAcceleration
from torchsph.learning.rollout import RolloutResult, detach_state, fixed_pairs, rebuild_pairs, rollout

__all__ = ["rollout", "RolloutResult", "rebuild_pairs", "fixed_pairs", "detach_state", "PhysicalParameters",
           "ScaledKernel", "PARAMETER_NAMES", "ExplicitPressure", "PressureInputs", "PressureStage", "FrameUnits",
           "PerFrameAcceleration", "FrameStep", "FrameStepResult"]
