"""The discrete action space of the paper and GOAT-Bench."""

from __future__ import annotations

from enum import IntEnum


class Action(IntEnum):
    STOP = 0
    FORWARD = 1  # 0.25 m
    TURN_LEFT = 2  # 30 deg counter-clockwise
    TURN_RIGHT = 3  # 30 deg clockwise
    TURN_LEFT_S = 4  # 10 deg
    TURN_RIGHT_S = 5

    @property
    def is_turn(self) -> bool:
        return self in (Action.TURN_LEFT, Action.TURN_RIGHT, Action.TURN_LEFT_S, Action.TURN_RIGHT_S)

    def turn_sign(self) -> int:
        """+1 counter-clockwise, -1 clockwise, 0 otherwise."""
        if self in (Action.TURN_LEFT, Action.TURN_LEFT_S):
            return 1
        if self in (Action.TURN_RIGHT, Action.TURN_RIGHT_S):
            return -1
        return 0
