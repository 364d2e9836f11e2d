"""The stage of a real rig: a person, asked through a callback (the CLI shows a prompt)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from enroll.devices.base import Board

_ORDINAL = ("first", "second", "third", "fourth", "fifth", "sixth")


@dataclass(frozen=True)
class HumanStage:
    """Implements `Stage` by asking a person. `ask(message)` returns once they are done; it may
    raise (e.g. EnrollError when there is nobody to answer)."""

    ask: Callable[[str], None]

    def clear(self) -> None:
        self.ask("Take everything off the plate (the camera needs a view of the empty plate).")

    def place_object(self, sequence: int) -> None:
        which = _ORDINAL[sequence] if sequence < len(_ORDINAL) else f"#{sequence + 1}"
        hint = "" if sequence == 0 else ", lying differently from before"
        self.ask(f"Put the object on the plate in its {which} resting pose{hint}.")

    def place_board(self, board: Board) -> None:
        w, h = board.size_m
        self.ask(
            f"Lay the calibration board ({w * 100:.0f} x {h * 100:.0f} cm) flat on the plate, "
            "roughly centred."
        )
