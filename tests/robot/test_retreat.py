"""The open gripper's retreat after a place (:meth:`robot.procedure_steps.Steps._retreat`): near the
edge of the arm's reach a shorter back-off is taken instead of failing the scan."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from robot.errors import PlanningError
from robot.procedure import ProcedureConfig
from robot.procedure_steps import Steps


class _Planner:
    """Lines whose goal backs off more than ``reach_m`` along -x of G are unreachable."""

    def __init__(self, reach_m: float) -> None:
        self.reach_m = reach_m
        self.calls: list[tuple[float, bool]] = []

    def fk(self, q: Any) -> np.ndarray:
        return np.eye(4)

    def line(self, q: Any, X: np.ndarray, check_collisions: bool = True, **_: Any) -> str:
        back = -float(X[0, 3])
        self.calls.append((round(back, 4), check_collisions))
        if back > self.reach_m:
            raise PlanningError(f"no IK solution at {back:.3f} m")
        return f"line {back:.3f}"


class _Cell:
    def joint_positions(self) -> np.ndarray:
        return np.zeros(7)


def _steps(reach_m: float) -> tuple[Steps, _Planner]:
    steps = Steps.__new__(Steps)  # only what _retreat reads
    planner = _Planner(reach_m)
    steps.planner, steps.cell, steps.config = planner, _Cell(), ProcedureConfig()  # type: ignore[assignment]
    steps._object_pairs = lambda: []  # type: ignore[method-assign]
    steps._finger_support_pairs = lambda: []  # type: ignore[method-assign]
    return steps, planner


def test_the_full_back_off_when_it_is_reachable() -> None:
    steps, planner = _steps(reach_m=1.0)
    assert steps._retreat() == "line 0.100"
    assert planner.calls == [(0.1, True)]


def test_a_shorter_back_off_near_the_edge_of_reach() -> None:
    steps, planner = _steps(reach_m=0.06)
    assert steps._retreat() == "line 0.050"
    # half the back-off, collision-checked, before any line without the checks
    assert planner.calls == [(0.1, True), (0.05, True)]


def test_no_reachable_back_off_raises_the_last_planning_error() -> None:
    steps, planner = _steps(reach_m=0.01)
    with pytest.raises(PlanningError, match=r"0\.025 m"):
        steps._retreat()
    assert planner.calls == [
        (0.1, True),
        (0.05, True),
        (0.025, True),
        (0.1, False),
        (0.05, False),
        (0.025, False),
    ]
