"""A small parser from typed supervisor text to controller commands.

Understood (case-insensitive, extra words ignored):

    keep lane | follow the road                  -> keep_lane
    change (to the) left/right lane, lane left   -> change_lane_left / change_lane_right
    slow down | speed up | stop | go             -> slow_down / speed_up / stop / go
    turn left/right (at the next intersection)   -> turn_left / turn_right
    go straight | straight on                    -> turn_straight
    take the exit | exit right                   -> take_exit
    take exit N | take the first/second/third exit | Nth exit   -> roundabout_exit_N

Unknown text raises :class:`UnknownCommand`, whose message lists what is understood.
"""

from __future__ import annotations

import re

ORDINALS = {
    "first": 1,
    "1st": 1,
    "second": 2,
    "2nd": 2,
    "third": 3,
    "3rd": 3,
    "1": 1,
    "2": 2,
    "3": 3,
}

UNDERSTOOD = (
    "keep lane",
    "follow the road",
    "change to the left lane",
    "change to the right lane",
    "merge left",
    "slow down",
    "speed up",
    "stop",
    "go",
    "turn left at the next intersection",
    "turn right at the next intersection",
    "go straight",
    "take the exit",
    "take exit 2 / take the second exit (roundabouts: 1-3)",
)


class UnknownCommand(ValueError):
    """Text the parser does not understand."""


def parse(text: str) -> str:
    """The controller command for ``text`` (see the module docstring)."""
    t = " ".join(re.findall(r"[a-z0-9]+", text.lower()))
    if not t:
        raise UnknownCommand(_help(text))
    m = re.search(r"\b(?:exit (1|2|3)\b|(first|second|third|1st|2nd|3rd) exit)", t)
    if m:
        return f"roundabout_exit_{ORDINALS[m.group(1) or m.group(2)]}"
    if re.search(r"\b(keep lane|follow the road|keep going|carry on)\b", t):
        return "keep_lane"
    if re.search(r"\b(change|switch|move|merge)\b.*\bleft\b|\blane left\b", t):
        return "change_lane_left"
    if re.search(r"\b(change|switch|move|merge)\b.*\bright\b|\blane right\b", t):
        return "change_lane_right"
    if re.search(r"\bturn left\b|\bleft turn\b", t):
        return "turn_left"
    if re.search(r"\bturn right\b|\bright turn\b", t):
        return "turn_right"
    if re.search(r"\bstraight\b", t):
        return "turn_straight"
    if re.search(r"\b(take|use)\b.*\bexit\b|\bexit right\b", t):
        return "take_exit"
    if re.search(r"\bslow\b|\bslower\b", t):
        return "slow_down"
    if re.search(r"\bspeed up\b|\bfaster\b|\baccelerate\b", t):
        return "speed_up"
    if re.search(r"\b(stop|halt)\b", t):
        return "stop"
    if re.fullmatch(r"(go|resume|continue|drive)( on)?", t):
        return "go"
    raise UnknownCommand(_help(text))


def _help(text: str) -> str:
    return f"did not understand {text!r}; try one of: " + "; ".join(UNDERSTOOD)
