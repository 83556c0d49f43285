"""Scenarios: the dataclasses (``config``), the strict file schema (``schema``) and the one seam from a
scenario to the components of a run (``build``)."""

from sim.scenario.config import (
    AgentSpec,
    EstimatorConfig,
    Gains,
    LeadersConfig,
    NoiseConfig,
    PlantConfig,
    SafetyConfig,
    Scenario,
    ScenarioError,
    SensorConfig,
    TimeConfig,
)
from sim.scenario.schema import load_scenario, parse_scenario

__all__ = [
    "AgentSpec",
    "EstimatorConfig",
    "Gains",
    "LeadersConfig",
    "NoiseConfig",
    "PlantConfig",
    "SafetyConfig",
    "Scenario",
    "ScenarioError",
    "SensorConfig",
    "TimeConfig",
    "load_scenario",
    "parse_scenario",
]
