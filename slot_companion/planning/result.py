"""The result every planner returns; the fallback policy lives in the supervisor, not here."""

from __future__ import annotations

import enum
from dataclasses import dataclass, field

import numpy as np


class PlanStatus(enum.Enum):
    """OK: converged (or the RTI step was taken and is finite); NOT_CONVERGED: usable but the
    solver hit its iteration limit; FAILED: do not use ``u0`` (solver error or non-finite output)."""

    OK = "ok"
    NOT_CONVERGED = "not_converged"
    FAILED = "failed"


@dataclass(frozen=True)
class PlanResult:
    """One planner solve.

    ``u0`` the first control; ``x_pred`` (N+1, nx) predicted states from the current state;
    ``u_pred`` (N, nu) controls; ``solve_time_s`` wall time of the solve; ``iterations`` SQP
    iterations; ``message`` the solver's own words when it did not succeed; ``extras``
    planner-specific outputs (e.g. the attitude setpoint) named with units.
    """

    status: PlanStatus
    u0: np.ndarray
    x_pred: np.ndarray
    u_pred: np.ndarray
    solve_time_s: float
    iterations: int
    message: str = ""
    extras: dict = field(default_factory=dict)

    @property
    def usable(self) -> bool:
        return self.status is not PlanStatus.FAILED
