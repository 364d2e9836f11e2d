"""The real rig's stage asks a person; without a terminal (and without --yes) that is an error."""

from __future__ import annotations

import io

import numpy as np
import pytest

from enroll.cli import _asker
from enroll.devices.base import Board, Stage
from enroll.devices.human import HumanStage
from enroll.errors import EnrollError


def test_human_stage_asks_for_each_step() -> None:
    asked: list[str] = []
    stage = HumanStage(asked.append)
    assert isinstance(stage, Stage)
    stage.clear()
    stage.place_object(0)
    stage.place_object(1)
    stage.place_board(Board(np.zeros((2, 2, 3), np.uint8), (0.23, 0.17)))
    assert "empty" in asked[0]
    assert "first resting pose" in asked[1] and "second" in asked[2] and "differently" in asked[2]
    assert "23 x 17 cm" in asked[3]


def test_prompt_without_a_terminal_names_yes(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr("sys.stdin", io.StringIO(""))
    with pytest.raises(EnrollError, match="--yes"):
        _asker(False)("Put the object on the plate.")
    _asker(True)("Put the object on the plate.")  # --yes: goes straight on
