"""The vehicle-job runner: blocking autopilot actions (arm, land) on one worker thread, never on the link's
threads and never in the mission's tick; and the arming sequence it runs."""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass
from typing import Any, Callable

from sewerdrone.errors import CommandDenied, VehicleError

log = logging.getLogger(__name__)


@dataclass
class Job:
    """One blocking vehicle action on the worker thread: its name, and its outcome once done."""

    name: str
    thread: threading.Thread
    done: bool = False
    error: str = ""


class VehicleJobs:
    """Runs one vehicle job at a time; :meth:`poll` hands back the finished one (once)."""

    def __init__(self, spawn: Callable[[Callable[[], None], str], threading.Thread] | None = None) -> None:
        self.current: Job | None = None
        self._spawn = spawn

    @property
    def busy(self) -> str:
        """The running job's name ("" when none runs)."""
        job = self.current
        return job.name if job is not None and not job.done else ""

    def start(self, name: str, fn: Callable[[], None]) -> Job:
        """Run ``fn`` on a new worker thread (``spawn``'s, when given: the bridge's, whose lockstep
        workers wait on the simulated clock). A :class:`VehicleError` becomes the job's ``error``; any
        other exception is logged with its traceback and becomes ``error`` too."""
        if self.busy:
            log.warning("vehicle job %s still running; %s waits", self.busy, name)

        def run() -> None:
            err = ""
            try:
                fn()
            except VehicleError as exc:
                err = str(exc)
            except Exception as exc:  # logged, and reported as the transition's reason
                log.exception("vehicle job %s failed", name)
                err = f"{type(exc).__name__}: {exc}"
            job.error = err
            job.done = True

        job = Job(name, None)  # type: ignore[arg-type]  # its thread is set below
        self.current = job
        if self._spawn is not None:
            job.thread = self._spawn(run, f"mission-{name}")
        else:
            job.thread = threading.Thread(target=run, name=f"mission-{name}", daemon=True)
            job.thread.start()
        return job

    def poll(self) -> Job | None:
        """The job that finished since the last poll (None while one runs or none ran)."""
        job = self.current
        if job is None or not job.done:
            return None
        self.current = None
        return job

    def join(self, timeout_s: float) -> None:
        """Wait up to ``timeout_s`` for the running job's thread."""
        job = self.current
        if job is not None and job.thread.is_alive():
            job.thread.join(timeout=timeout_s)


def arm_sequence(bridge: Any, yaw_rad: float | None, clock: Callable[[], float], retry_s: float, closing: threading.Event) -> None:
    """OFFBOARD, then arm. PX4 refuses both "temporarily" while its estimator settles or before the
    setpoint stream has run for about a second: retry those for ``retry_s`` of ``clock`` (the mission's
    own clock, so a lockstep or accelerated run retries for that much of its time, not of the wall clock),
    half a second apart by the bridge's clock (``bridge.sleep``, where the bridge has one)."""
    vs = bridge.state()
    bridge.set_position_target(vs.position_m, yaw_rad)  # hold on the ground while arming
    deadline = clock() + retry_s
    while True:
        try:
            if bridge.state().mode != "OFFBOARD":
                bridge.set_offboard()
            bridge.arm()
            return
        except CommandDenied as exc:
            if exc.result != "TEMPORARILY_REJECTED" or clock() >= deadline or closing.is_set():
                raise
            log.info("%s; retrying", exc)
            sleep = getattr(bridge, "sleep", None)
            if sleep is not None:
                sleep(0.5, closing)
            else:
                closing.wait(0.5)
