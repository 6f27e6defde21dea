"""The GoalVLM agent: one robot's policy (the paper's Algorithm 1 and what the product adds to it).

* ``goal`` -- the goal parsed once from its text, and which detections name it;
* ``sensing`` -- one step's perception (map, detections, confirmation, value map, memory sightings);
* ``skills`` -- the skill interface, the per-step context, the start scan and the glance;
* ``approach`` -- walking up to a confirmed goal or a lead (a remembered instance, a description's pointer);
* ``explore`` -- holding, asking for and walking to a frontier; ``scorers`` -- how frontiers are ranked;
* ``agent`` -- ``NavigationAgent``, the composition, with the arbiter that picks a skill each step.

Team rules live in ``goalvlm.team``; the agent only claims and follows.
"""

from goalvlm.agent.agent import NavigationAgent
from goalvlm.agent.goal import Goal
from goalvlm.agent.scorers import SCORERS
from goalvlm.agent.state import AgentObservation, AgentState, FrontierChoice, Mode

POLICIES = tuple(SCORERS)

__all__ = ["POLICIES", "SCORERS", "AgentObservation", "AgentState", "FrontierChoice", "Goal", "Mode",
           "NavigationAgent"]
