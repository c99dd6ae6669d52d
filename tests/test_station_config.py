"""The simulated station takes Drake's own configs from the scenario: the plant from ``plant_config``, the
Meshcat drawing from ``visualization`` on one of ``lcm_buses``, the simulator of HoldStill from
``simulator_config`` (docs/architecture.md, "The diagram")."""

import pytest
from pydrake.geometry import Meshcat
from pydrake.multibody.plant import DiscreteContactApproximation
from pydrake.systems.analysis import ExtractSimulatorConfig

from lapclip.diagrams.scenario import LoadScenario
from lapclip.diagrams.station import HoldStill, MakeStation


def _system_names(diagram) -> set[str]:
    return {s.get_name() for s in diagram.GetSystems()}


@pytest.fixture(scope="module")
def meshcat():
    return Meshcat()


def test_plant_and_simulator_follow_the_scenario():
    scenario = LoadScenario(scenario_name="Sim", data=(
        "{camera: {render_scale: 0.1}, plant_config: {time_step: 0.002}, "
        "simulator_config: {max_step_size: 0.01, publish_every_time_step: true}}"))
    diagram, parts = MakeStation(scenario, return_parts=True)
    assert parts.plant.time_step() == pytest.approx(0.002)
    assert parts.plant.get_discrete_contact_approximation() == DiscreteContactApproximation.kLagged
    simulator, context = HoldStill(diagram, scenario, 0.01)
    applied = ExtractSimulatorConfig(simulator)
    assert applied.max_step_size == pytest.approx(0.01) and applied.publish_every_time_step
    assert context.get_time() == pytest.approx(0.01)


def test_meshcat_drawing_follows_the_visualization_config(meshcat):
    default = LoadScenario(scenario_name="Sim", data="{camera: {render_scale: 0.1}}")
    names = _system_names(MakeStation(default, meshcat))
    assert "meshcat_visualizer(illustration)" in names           # illustration only, by default
    assert not any("proximity" in n or "inertia" in n or "contact" in n for n in names)
    # On a memq://null bus: no LCM visualization messages at all, Meshcat still drawn.
    quiet = LoadScenario(scenario_name="Sim", data=(
        "{camera: {render_scale: 0.1}, lcm_buses: {none: {lcm_url: 'memq://null'}}, "
        "visualization: {lcm_bus: none, publish_proximity: true}}"))
    names = _system_names(MakeStation(quiet, meshcat))
    assert "meshcat_visualizer(illustration)" in names and "meshcat_visualizer(proximity)" in names
    assert not any(n.startswith("drake_visualizer") for n in names)
    # Without a Meshcat nothing is drawn (and no LCM bus is made).
    assert not any("visualizer" in n or n.startswith("DrakeLcm") for n in _system_names(MakeStation(default)))
