"""The mission's states, its transition table and the operator commands each state accepts.

Everything here is data and pure functions: :data:`TRANSITIONS` lists, for every state, the states it may
go to (the mission refuses any other transition, see :func:`check_transition`), and
:func:`decide_command` answers an operator command from a :class:`CommandContext` (what the mission knows
at that moment) with a :class:`CommandDecision`: accepted or not, why, and what the mission does.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

from sewerdrone.messages import CommandName, MissionStateName as S

#: States in which the drone is (or may be) in the air.
AIRBORNE = frozenset(
    {S.TAKEOFF, S.SEARCH, S.AWAIT_TARGET, S.APPROACH, S.ALIGN, S.DESCEND, S.AT_BOTTOM, S.ASCEND, S.RETURN, S.HOLD, S.ABORT, S.FAILSAFE, S.LAND}
)
#: States from which HOLD and ABORT are accepted.
INTERRUPTIBLE = frozenset(AIRBORNE - {S.LAND, S.FAILSAFE})
#: States in which a target may be chosen.
TARGET_STATES = frozenset({S.SEARCH, S.AWAIT_TARGET, S.HOLD})
#: States that the autopilot's heartbeat loss turns into FAILSAFE.
FAILSAFE_FROM = frozenset(AIRBORNE - {S.LAND, S.FAILSAFE})

_FLOW: dict[S, frozenset[S]] = {
    S.IDLE: frozenset({S.ARMING}),
    S.LANDED: frozenset({S.ARMING}),
    S.ARMING: frozenset({S.TAKEOFF, S.IDLE}),
    S.TAKEOFF: frozenset({S.SEARCH, S.LAND}),
    S.SEARCH: frozenset({S.AWAIT_TARGET, S.APPROACH}),
    S.AWAIT_TARGET: frozenset({S.APPROACH}),
    # APPROACH / ALIGN → AWAIT_TARGET: the goal is no confirmed manhole, or the ToF sees no opening under it
    S.APPROACH: frozenset({S.ALIGN, S.AWAIT_TARGET}),
    S.ALIGN: frozenset({S.DESCEND, S.AWAIT_TARGET}),
    S.DESCEND: frozenset({S.AT_BOTTOM}),
    S.AT_BOTTOM: frozenset({S.ASCEND}),
    S.ASCEND: frozenset({S.RETURN}),
    S.ABORT: frozenset({S.RETURN}),
    S.RETURN: frozenset({S.LAND}),
    S.LAND: frozenset({S.LANDED}),
    # HOLD resumes the state it interrupted (FAILSAFE → HOLD keeps the one before FAILSAFE); a target chosen
    # in HOLD starts an APPROACH
    S.HOLD: frozenset((INTERRUPTIBLE - {S.HOLD}) | {S.LAND}),
    S.FAILSAFE: frozenset({S.HOLD, S.ABORT}),
}


def _table() -> dict[S, frozenset[S]]:
    out: dict[S, frozenset[S]] = {}
    for st in S:
        extra: set[S] = set()
        if st in INTERRUPTIBLE:
            extra |= {S.HOLD, S.ABORT, S.LAND}  # operator (and failsafes) from any state in the air
        if st in FAILSAFE_FROM:
            extra.add(S.FAILSAFE)
        out[st] = frozenset((_FLOW.get(st, frozenset()) | extra) - {st})
    return out


#: For every state, the states the mission may enter from it.
TRANSITIONS: dict[S, frozenset[S]] = _table()


def check_transition(old: S, new: S) -> None:
    """Raise ``ValueError`` naming both states when ``old → new`` is not in :data:`TRANSITIONS`."""
    if new not in TRANSITIONS.get(old, frozenset()):
        allowed = ", ".join(sorted(s.value for s in TRANSITIONS.get(old, frozenset())))
        raise ValueError(f"transition {old.value} → {new.value} is not in the mission's table (from {old.value}: {allowed})")


class Action(str, enum.Enum):
    """What the mission does with an accepted command."""

    NONE = "none"
    ARM = "arm"
    HOLD = "hold"
    RESUME = "resume"
    ASCEND = "ascend"
    ABORT = "abort"
    LAND = "land"
    REQUEST_DESCENT = "request_descent"


@dataclass(frozen=True)
class CommandContext:
    """What an operator command is judged on."""

    state: S
    held_state: S
    job_busy: str  # the running vehicle job's name, "" when none
    connected: bool | None  # None: no vehicle state yet
    battery_pct: float | None
    min_takeoff_battery_pct: float
    below_street: bool


@dataclass(frozen=True)
class CommandDecision:
    ok: bool
    reason: str
    action: Action = Action.NONE

    def __bool__(self) -> bool:
        return self.ok


def decide_command(cmd: CommandName, ctx: CommandContext) -> CommandDecision:
    """Accept or refuse ``cmd`` in ``ctx``; the reason says why (a refusal names what is missing)."""
    st = ctx.state
    no = lambda why: CommandDecision(False, why)  # noqa: E731
    if cmd == CommandName.TAKEOFF:
        if st not in (S.IDLE, S.LANDED):
            return no(f"take-off only from IDLE or LANDED, the drone is in {st.value}")
        if ctx.job_busy:
            return no(f"the autopilot is busy ({ctx.job_busy})")
        if ctx.connected is False:
            return no("no heartbeat from the autopilot")
        if ctx.battery_pct is not None and ctx.battery_pct < ctx.min_takeoff_battery_pct:
            return no(f"battery {ctx.battery_pct:.0f} % is below the {ctx.min_takeoff_battery_pct:.0f} % "
                      "needed to take off (the reserve to climb out and return, plus an inspection)")
        return CommandDecision(True, "arming", Action.ARM)
    if cmd == CommandName.HOLD:
        if st == S.HOLD:
            return no("already holding")
        if st not in INTERRUPTIBLE:
            return no(f"hold only in the air, the drone is in {st.value}")
        return CommandDecision(True, "holding position", Action.HOLD)
    if cmd == CommandName.RESUME:
        if st == S.HOLD:
            return CommandDecision(True, f"resuming {ctx.held_state.value}", Action.RESUME)
        if st == S.AT_BOTTOM:
            return CommandDecision(True, "ascending", Action.ASCEND)
        return no(f"nothing to resume in {st.value} (resume works in HOLD and AT_BOTTOM)")
    if cmd == CommandName.ABORT:
        if st == S.ABORT:
            return no("already aborting")
        if st not in INTERRUPTIBLE:
            return no(f"abort only in the air, the drone is in {st.value}")
        return CommandDecision(True, "climbing out along the flown path, then return and land", Action.ABORT)
    if cmd == CommandName.LAND:
        if st == S.LAND:
            return no("already landing")
        if st not in INTERRUPTIBLE:
            return no(f"land only in the air, the drone is in {st.value}")
        if ctx.below_street:
            return no("the drone is inside the shaft: abort first to climb out")
        return CommandDecision(True, "landing here", Action.LAND)
    if cmd == CommandName.START_DESCENT:
        if st == S.ALIGN:
            return CommandDecision(True, "descent starts once aligned over the manhole", Action.REQUEST_DESCENT)
        if st == S.APPROACH:
            return CommandDecision(True, "descent will start once over the manhole and aligned", Action.REQUEST_DESCENT)
        if st == S.HOLD and ctx.held_state in (S.ALIGN, S.APPROACH):
            return CommandDecision(True, f"descent will start after resume ({ctx.held_state.value})", Action.REQUEST_DESCENT)
        if st == S.DESCEND:
            return no("already descending")
        return no(f"start_descent needs a target first (APPROACH or ALIGN), the drone is in {st.value}")
    return no(f"unhandled command {cmd.value}")
