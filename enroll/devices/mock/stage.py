"""The simulator's stage: puts the object or the board on the plate, instantly."""

from __future__ import annotations

from enroll.devices.base import Board
from enroll.devices.mock.world import MockWorld
from enroll.errors import InvalidInputError


class MockStage:
    """A Stage over a MockWorld: sequence s gets the s-th most probable distinct resting pose."""

    def __init__(self, world: MockWorld) -> None:
        self.world = world

    def clear(self) -> None:
        self.world.clear()

    def place_object(self, sequence: int) -> None:
        if sequence < 0:
            raise InvalidInputError(f"sequence index must be >= 0, got {sequence}")
        self.world.place_object(int(sequence))

    def place_board(self, board: Board) -> None:
        w, h = board.size_m
        if not (w > 0 and h > 0):
            raise InvalidInputError(f"board size must be positive, got {board.size_m}")
        self.world.place_board(board)
