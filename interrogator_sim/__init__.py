"""Simulated FBG interrogator: rail strain under trains, read-out, scenarios, ground truth.

Never imports ``pipeline`` (a simulator sharing code with the detector proves nothing).
"""

from interrogator_sim.recording import write_recording
from interrogator_sim.scenario import Scenario, ScenarioError, load_scenario
from interrogator_sim.simulator import SimBlock, Simulator

__all__ = ["Scenario", "ScenarioError", "SimBlock", "Simulator", "load_scenario",
           "write_recording"]
