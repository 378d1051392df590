"""Driving agents: one interface, ``reset(route)`` and ``act(observation) -> Action``.

Agents available here: ``expert`` (privileged planner). The agents issue adds the floors, the
graded base agents and the command-following controller.
"""

from __future__ import annotations

from sim.agents.base import Agent, make_agent, registered_agents

__all__ = ["Agent", "make_agent", "registered_agents"]
