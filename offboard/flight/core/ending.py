"""How a flight ended, as pure rules: the first cause wins, and the shutdown's and the outcome judge's findings
amend its one-line reason (docs/offboard-app.md, "Failures and the shutdown")."""
from __future__ import annotations

import traceback
from pathlib import Path

from offboard.flight.core.flight_types import Cause


class Ending:
    """The flight's cause (None while nothing ended it) and its reason line."""

    def __init__(self) -> None:
        self.cause: Cause | None = None
        self.reason = ""

    def first(self, cause: Cause, reason: str) -> bool:
        """Record `cause` unless one already ended the flight; True if it did now."""
        if self.cause is not None:
            return False
        self.cause, self.reason = cause, reason
        return True

    def after_shutdown(self, cause: Cause, problem: str, *, interrupts: int, signal: str, taken_over: bool,
                       down: bool = True) -> None:
        """The shutdown for `cause` is over: a problem of a clean flight makes it refused, of any other an addition;
        else the line says the vehicle landed and was disarmed where that is news, and only when the vehicle's own
        state says so (`down`: VehicleStatus.down; issue 28: forged heartbeats ended a flight "landed and
        disarmed" with the vehicle hovering armed at 2 m)."""
        claims = (cause is Cause.INTERRUPTED and interrupts == 1) or cause is Cause.DIVERGED or taken_over
        if not problem and claims and not down:
            problem = "the vehicle's own state does not say landed and disarmed: its failsafe is in charge"
        if problem:
            if cause is Cause.DONE:
                self.cause, self.reason = Cause.REFUSED, problem
            else:
                self.reason = f"{self.reason}; {problem}"
        elif cause is Cause.INTERRUPTED and interrupts == 1:
            self.reason = f"interrupted ({signal}): landed and disarmed"
        elif cause is Cause.DIVERGED or taken_over:
            self.reason = f"{self.reason}; landed and disarmed"

    def after_judge(self, cause: Cause, verdict: str, struck: bool) -> None:
        """The outcome judge's verdict: a flight that did not happen as flown is not complete; a ground strike is
        named whatever else ended the flight."""
        if cause is Cause.DONE and self.cause is None:
            self.cause, self.reason = Cause.GROUND, verdict
        elif struck:
            self.reason = f"{self.reason}; {verdict}"

    def result(self) -> tuple[Cause, str]:
        cause = self.cause or Cause.DONE
        return cause, self.reason or ("flight complete: landed and disarmed" if cause is Cause.DONE else cause.name)


def internal_error(exc: BaseException) -> str:
    """The reason line of a flight a bug ended (Cause.ERROR): where it was raised, its type and message."""
    where = traceback.extract_tb(exc.__traceback__)[-1] if exc.__traceback__ else None
    at = f" at {Path(where.filename).name}:{where.lineno}" if where else ""
    return f"internal error{at}: {type(exc).__name__}: {exc}"
