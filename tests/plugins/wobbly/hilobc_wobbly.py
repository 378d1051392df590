"""An example HiL-OBC agent plugin: any ``act(observation)`` function becomes an agent."""

from sim.agents.base import FunctionAgent


def act(obs):
    """Follow the desired path at the plan's speed: steer on the path and heading errors,
    throttle or brake on the speed error."""
    p, m = obs.plan, obs.motion
    steer = -0.15 * p.e_path - 1.2 * p.heading_error
    dv = p.desired_speed - m.speed
    return steer, max(0.0, min(1.0, 0.3 * dv)), max(0.0, min(1.0, -0.3 * dv))


def make(seed: int = 0) -> FunctionAgent:
    """Wobbly: a path follower in ten lines (an example plugin)."""
    return FunctionAgent("wobbly", act)


make.description = "Example plugin: follows the desired path at the plan's speed, ignores traffic."
