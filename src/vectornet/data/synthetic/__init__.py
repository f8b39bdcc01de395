"""Synthetic driving scenes: the built-in default data, generated deterministically by seed and index.

Each scene is a 3- or 4-way intersection with multi-lane arms, turn connectors, crosswalks and stop
signs, and agents that follow lanes, turn, change lanes, follow each other (IDM), stop at stop signs
and yield to pedestrians; the focal vehicle's future is largely decided by the map and the traffic.
"""

from vectornet.data.synthetic.config import PROTOCOLS, SyntheticConfig, protocol_config
from vectornet.data.synthetic.scene import SyntheticSource, generate_scenario, scenario_key

__all__ = ["PROTOCOLS", "SyntheticConfig", "SyntheticSource", "generate_scenario", "protocol_config", "scenario_key"]
