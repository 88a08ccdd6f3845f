"""The EISPH scheme (Nomeritae et al. 2016)."""

from torchsph.eisph.config import EISPHConfig, ViscosityForm, WallSlip
from torchsph.eisph.forces import BodyForce, ConstantAcceleration, ReversePoiseuilleAcceleration
from torchsph.eisph.map_boundaries import MapBoundaryStage, MapBody, MapContact, PenetrationCounter
from torchsph.eisph.parameters import PhysicalParameters, ScaledKernel
from torchsph.eisph.stages import ExplicitPressure, PressureInputs, PressureStage
from torchsph.eisph.step import Acceleration, EISPHFields, EISPHStep, StepResult

__all__ = ["EISPHConfig", "ViscosityForm", "WallSlip", "BodyForce", "ConstantAcceleration",
           "ReversePoiseuilleAcceleration", "EISPHStep", "EISPHFields", "Acceleration", "StepResult",
           "PhysicalParameters", "ScaledKernel", "ExplicitPressure", "PressureInputs", "PressureStage", "MapBody",
           "MapBoundaryStage", "MapContact", "PenetrationCounter"]
