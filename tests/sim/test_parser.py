"""Typed text -> controller commands."""

import pytest

from sim.agents.controller import COMMANDS
from sim.agents.parser import UnknownCommand, parse


@pytest.mark.parametrize(
    ("text", "cmd"),
    [
        ("turn right at the next intersection", "turn_right"),
        ("Turn LEFT at the next intersection!", "turn_left"),
        ("go straight at the next intersection", "turn_straight"),
        ("slow down", "slow_down"),
        ("speed up", "speed_up"),
        ("stop", "stop"),
        ("go", "go"),
        ("take exit 2", "roundabout_exit_2"),
        ("at the roundabout, take the third exit", "roundabout_exit_3"),
        ("take the exit on the right", "take_exit"),
        ("change to the left lane", "change_lane_left"),
        ("change to the right lane", "change_lane_right"),
        ("keep lane", "keep_lane"),
        ("follow the road", "keep_lane"),
    ],
)
def test_parse(text, cmd):
    assert parse(text) == cmd
    assert cmd in COMMANDS


@pytest.mark.parametrize("text", ["do a barrel roll", "", "   ", "exit 7"])
def test_unknown_text_lists_what_is_understood(text):
    with pytest.raises(UnknownCommand) as e:
        parse(text)
    assert "try one of" in str(e.value) and "slow down" in str(e.value)


def test_every_route_instruction_parses_to_its_command():
    from sim.road.routes import get_route, suite_ids

    for rid in suite_ids(0)[:20]:
        for ins in get_route(rid).instructions:
            assert parse(ins.text) == ins.command, ins.text
