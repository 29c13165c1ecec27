"""``sewerdrone bench soak``: the whole system for a long time, with a browser attached.

Starts the simulator, the onboard processes and the ground station exactly as ``sewerdrone demo``
does (:func:`sewerdrone.demo.start_processes`), attaches a headless Chromium to the operator's page
and keeps everything busy at full rates: the drone takes off and hovers while the scripted soak sends
a command every ``--command-period-s`` (HOLD/RESUME pairs; ``--mode mission`` instead flies the
scripted mission over and over and sends START_DESCENT probes, which the drone accepts only where the
mission wants them and rejects with an ack everywhere else). Every command must come back with the
drone's ack: one with ``delivered: false``, an HTTP error or no answer at all counts as lost.

The resident memory (``VmRSS``) of every process is sampled every few seconds: sim, onboard, ground
station and the browser (its whole process tree summed). The growth of each is reported in % from
the steady state after a warm-up to the end of the run, each end estimated robustly as the median of
a window of samples. A PNG plot of RSS over time and a CSV of the samples go to ``--out``.

The soak clock starts once the system is in steady state (browser drawing frames, drone airborne in
hover mode); ``--minutes`` is the length of that steady part.
"""

from __future__ import annotations

import argparse
import csv
import json
import logging
import os
import secrets
import socket
import statistics
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence, TextIO

log = logging.getLogger(__name__)

CHROMIUM = "/usr/bin/chromium"
LAUNCH_ARGS = ("--no-sandbox", "--disable-gpu", "--disable-background-networking", "--no-first-run")
#: Process names in the report, in plotting order; ``browser`` is Chromium's whole process tree.
PROCESS_NAMES = ("sim", "onboard", "groundstation", "browser")
#: Mission states on the ground (the rest count as airborne time).
GROUND_STATES = frozenset({"IDLE", "LANDED", "ARMING"})
#: Mission states in which the hover soak holds and resumes.
HOVER_STATES = frozenset({"SEARCH", "AWAIT_TARGET"})


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--minutes", type=float, default=30.0, help="length of the steady part of the run (default 30)")
    parser.add_argument("--mode", choices=("hover", "mission"), default="hover",
                        help="hover: take off once and hold/resume; mission: fly the scripted mission over and over")
    parser.add_argument("--command-period-s", type=float, default=2.0, help="one command every this many seconds (default 2)")
    parser.add_argument("--sample-s", type=float, default=None,
                        help="RSS sampling period (default: the run / 60, within [1, 5] s)")
    parser.add_argument("--warmup-s", type=float, default=None,
                        help="steady-state samples before this are not used for growth (default: 10%% of the run, at most 120 s)")
    parser.add_argument("--max-growth-pct", type=float, default=10.0, help="target: total RSS growth at most this (default 10)")
    parser.add_argument("--out", default="artifacts/soak", help="output dir: plot, samples CSV, process log (default artifacts/soak)")
    parser.add_argument("--with-3d", action="store_true", help="keep the page's 3D view open (software WebGL: heavy)")
    parser.add_argument("--algorithm", choices=("aamed", "contour"), default="aamed", help="ellipse detector")
    parser.add_argument("--scenario", default=None, help="simulator scenario file (TOML)")
    parser.add_argument("--seed", type=int, default=None, help="random scenario from this seed")
    parser.add_argument("--min-takeoff-battery-pct", type=float, default=50.0,
                        help="hover: take off again after a landing only with this much battery (default 50; "
                             "the sim's battery lasts 20 min at hover, the reserve failsafe lands it before)")
    parser.add_argument("--no-record", action="store_true",
                        help="the ground station does not record the mission log (default: it does, as in the field)")
    parser.add_argument("--keep-log", action="store_true",
                        help="keep the recorded mission log in --out/missions (default: delete it, report its size)")
    parser.add_argument("--startup-timeout-s", type=float, default=180.0, help="give up if not in steady state by then")


# -- pure parts: memory estimates ------------------------------------------------------------


@dataclass(frozen=True)
class Growth:
    """Memory growth of one process over the steady part of a run.

    Attributes
    ----------
    start_kb, end_kb : float
        Median RSS of the first and the last window of steady samples, in KiB.
    pct : float
        ``100 * (end_kb - start_kb) / start_kb``.
    peak_kb : float
        Largest steady sample, in KiB.
    samples : int
        Steady samples used (at or after the warm-up).
    reason : str
        Why there is no estimate (empty when there is one).
    """

    start_kb: float = 0.0
    end_kb: float = 0.0
    pct: float = 0.0
    peak_kb: float = 0.0
    samples: int = 0
    reason: str = ""

    def __bool__(self) -> bool:
        return not self.reason


def rss_growth(times_s: Sequence[float], rss_kb: Sequence[float | None], *, warmup_s: float,
               window: int = 12) -> Growth:
    """Robust RSS growth from the end of a warm-up to the end of a run.

    Parameters
    ----------
    times_s : (N,) sequence of float
        Sample times in seconds since the start of the steady part (earlier samples may be negative).
    rss_kb : (N,) sequence of float or None
        RSS at those times in KiB; ``None`` where the process could not be read (ignored).
    warmup_s : float
        Samples before this time are not used.
    window : int
        Samples in each median window; shrunk to a third of the steady samples on short runs.

    Returns
    -------
    Growth
        Falsy with a reason when fewer than 2 usable samples remain after the warm-up.
    """
    if len(times_s) != len(rss_kb):
        raise ValueError(f"times_s and rss_kb must have the same length, got {len(times_s)} and {len(rss_kb)}")
    if window < 1:
        raise ValueError(f"window must be at least 1, got {window}")
    steady = [float(v) for t, v in zip(times_s, rss_kb) if t >= warmup_s and v is not None and v > 0]
    if len(steady) < 2:
        return Growth(samples=len(steady), reason=f"only {len(steady)} sample(s) after the warm-up of {warmup_s:.0f} s")
    k = max(1, min(window, len(steady) // 3))
    start = statistics.median(steady[:k])
    end = statistics.median(steady[-k:])
    return Growth(start_kb=start, end_kb=end, pct=100.0 * (end - start) / start, peak_kb=max(steady), samples=len(steady))


def _ppid_map() -> dict[int, int]:
    """pid → parent pid of every process visible in /proc."""
    out: dict[int, int] = {}
    for entry in os.scandir("/proc"):
        if not entry.name.isdigit():
            continue
        try:
            with open(f"/proc/{entry.name}/stat", "rb") as f:
                stat = f.read()
        except OSError:
            continue
        # "pid (comm) state ppid ...": comm may hold spaces and parentheses, so split after the last ')'
        rest = stat[stat.rfind(b")") + 2:].split()
        if len(rest) >= 2:
            out[int(entry.name)] = int(rest[1])
    return out


def descendants(root_pid: int, ppids: Mapping[int, int] | None = None) -> list[int]:
    """``root_pid`` and every process below it (children, grandchildren, ...)."""
    ppids = _ppid_map() if ppids is None else ppids
    children: dict[int, list[int]] = {}
    for pid, ppid in ppids.items():
        children.setdefault(ppid, []).append(pid)
    out, todo = [], [root_pid]
    while todo:
        pid = todo.pop()
        out.append(pid)
        todo.extend(children.get(pid, ()))
    return out


def vm_rss_kb(pid: int) -> int | None:
    """VmRSS of one process in KiB from /proc/<pid>/status; None if it is gone or unreadable."""
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1])
    except (OSError, ValueError, IndexError):
        return None
    return None  # kernel threads and zombies have no VmRSS


def pss_kb(pid: int) -> int | None:
    """Proportional set size of one process in KiB (shared pages split among their users), from
    /proc/<pid>/smaps_rollup; None if it is gone or unreadable."""
    try:
        with open(f"/proc/{pid}/smaps_rollup") as f:
            for line in f:
                if line.startswith("Pss:"):
                    return int(line.split()[1])
    except (OSError, ValueError, IndexError):
        return None
    return None


def tree_pss_kb(pids: Iterable[int]) -> int | None:
    """Sum of PSS over processes (no double counting of shared pages); None when none could be read."""
    values = [v for v in (pss_kb(p) for p in pids) if v is not None]
    return sum(values) if values else None


def tree_rss_kb(pids: Iterable[int]) -> int | None:
    """Sum of VmRSS over processes; None when none of them could be read."""
    values = [v for v in (vm_rss_kb(p) for p in pids) if v is not None]
    return sum(values) if values else None


def browser_pids(harness_pid: int, ppids: Mapping[int, int] | None = None) -> list[int]:
    """Chromium processes below ``harness_pid`` (Playwright's driver starts them), by executable."""
    ppids = _ppid_map() if ppids is None else ppids
    out = []
    for pid in descendants(harness_pid, ppids):
        try:
            exe = os.readlink(f"/proc/{pid}/exe")
        except OSError:
            continue
        if "chrom" in os.path.basename(exe):
            out.append(pid)
    return out


# -- the run ---------------------------------------------------------------------------------


@dataclass
class _Commands:
    sent: int = 0
    acked: int = 0
    accepted: int = 0
    rejected: int = 0
    lost: int = 0
    lost_reasons: list[str] = field(default_factory=list)
    rtt_ms: list[float] = field(default_factory=list)

    def record(self, name: str, reply: dict[str, Any] | None, error: str = "") -> None:
        self.sent += 1
        if reply is not None and reply.get("delivered") is True:
            self.acked += 1
            if reply.get("accepted"):
                self.accepted += 1
            else:
                self.rejected += 1
            if isinstance(reply.get("rtt_ms"), (int, float)):
                self.rtt_ms.append(float(reply["rtt_ms"]))
            return
        self.lost += 1
        why = error or (reply or {}).get("reason") or "no reply"
        if len(self.lost_reasons) < 20:
            self.lost_reasons.append(f"{name}: {why}")
        log.warning("command %s lost: %s", name, why)


class _Api:
    """The few HTTP calls the soak makes, each translated into a reply dict or an error string."""

    def __init__(self, base_url: str, token: str, drone_id: str) -> None:
        import httpx

        self._httpx = httpx
        # longer than the ground station's request timeout, so a slow drone shows as delivered: false
        self.client = httpx.Client(base_url=base_url, headers={"Authorization": f"Bearer {token}"}, timeout=15.0)
        self.drone_id = drone_id

    def state(self) -> dict[str, Any] | None:
        try:
            r = self.client.get(f"/api/drones/{self.drone_id}/state")
        except self._httpx.HTTPError:
            return None
        return r.json() if r.status_code == 200 else None

    def mission_state(self) -> str | None:
        return _mission_state(self.state())


    def command(self, name: str) -> tuple[dict[str, Any] | None, str]:
        try:
            r = self.client.post(f"/api/drones/{self.drone_id}/commands", json={"command": name})
        except self._httpx.HTTPError as exc:
            return None, f"HTTP error: {type(exc).__name__}: {exc}"
        if r.status_code != 200:
            return None, f"HTTP {r.status_code}: {r.text[:200]}"
        try:
            return r.json(), ""
        except ValueError:
            return None, "the reply is not JSON"

    def close(self) -> None:
        self.client.close()


def _mission_state(st: dict[str, Any] | None) -> str | None:
    return ((st or {}).get("mission") or {}).get("state")


def _battery_pct(st: dict[str, Any] | None) -> float | None:
    v = ((st or {}).get("vehicle") or {}).get("battery_pct")
    return float(v) if isinstance(v, (int, float)) else None


def _free_tcp_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _demo_args(args: argparse.Namespace, port: int, out: Path) -> argparse.Namespace:
    """The namespace ``sewerdrone demo`` would get, so :func:`start_processes` sees every field it reads."""
    from sewerdrone import demo

    p = argparse.ArgumentParser()
    demo.configure(p)
    ns = p.parse_args(["--port", str(port), "--algorithm", args.algorithm])
    ns.scenario, ns.seed = args.scenario, args.seed
    ns.no_record = args.no_record
    if hasattr(ns, "log_dir"):
        ns.log_dir = str(out / "missions")
    return ns


class _Soak:
    def __init__(self, args: argparse.Namespace, err: TextIO) -> None:
        self.args = args
        self.err = err
        self.t0 = time.monotonic()       # wall start; steady start set later
        self.t_steady: float | None = None
        self.samples: list[dict[str, Any]] = []   # {"t_s", name: kb|None ...}
        self.commands = _Commands()
        self.states: list[str] = []
        self.frames_at_steady = 0
        self.frames = 0
        self.frame_stalls = 0
        self.missions_ok = 0
        self.missions_failed = 0
        self.mission_reasons: list[str] = []
        self.exits: list[str] = []
        self.battery_pct: float | None = None
        self.airborne_s = 0.0
        self.sample_s = 5.0
        self._last_sample = -1e9

    def say(self, text: str) -> None:
        t = time.monotonic() - (self.t_steady if self.t_steady is not None else self.t0)
        phase = "soak" if self.t_steady is not None else "setup"
        print(f"[soak {phase} {t:7.1f} s] {text}", file=self.err, flush=True)

    def sample(self, procs: list[tuple[str, Any]]) -> dict[str, Any]:
        self._last_sample = time.monotonic()
        ppids = _ppid_map()
        row: dict[str, Any] = {"mono": self._last_sample}
        for name, p in procs:
            row[name] = tree_rss_kb(descendants(p.pid, ppids)) if p.poll() is None else None
        chromium = browser_pids(os.getpid(), ppids)
        row["browser"] = tree_rss_kb(chromium)
        # summed RSS counts the pages Chromium's processes share once per process: PSS does not
        row["browser_pss"] = tree_pss_kb(chromium)
        self.samples.append(row)
        return row

    def maybe_sample(self, procs: list[tuple[str, Any]]) -> None:
        """A sample if the last one is at least ``sample_s`` old (during setup: shows the start-up climb)."""
        if time.monotonic() - self._last_sample >= self.sample_s:
            self.sample(procs)

    def note_state(self, s: str | None) -> None:
        if s and (not self.states or self.states[-1] != s):
            self.states.append(s)


def _wait(pred, timeout_s: float, period_s: float = 0.5) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(period_s)
    return False


def _mission_loop(base_url: str, token: str, drone_id: str, soak: _Soak, stop: threading.Event) -> None:
    """Fly the scripted mission over and over until ``stop``; a failed one is landed and retried."""
    from sewerdrone.operator_script import fly_mission

    api = _Api(base_url, token, drone_id)
    try:
        while not stop.is_set():
            out = fly_mission(base_url, token, drone_id, timeout_s=900, stop=stop, progress=None)
            if stop.is_set():
                break
            if out.ok:
                soak.missions_ok += 1
                soak.say(f"mission {soak.missions_ok + soak.missions_failed} complete in {out.duration_s:.0f} s")
            else:
                soak.missions_failed += 1
                soak.mission_reasons.append(out.reason)
                soak.say(f"mission failed: {out.reason}; landing and starting again")
                api.command("abort")
                stop.wait(5.0)
                api.command("land")
    except Exception:  # a bug here must end the mission loop visibly, not silently
        log.exception("mission loop failed")
    finally:
        api.close()


def run(args: argparse.Namespace) -> int:
    from sewerdrone.demo import start_processes, stop_processes

    if args.minutes <= 0:
        log.error("--minutes must be positive, got %s", args.minutes)
        return 2
    if args.command_period_s <= 0:
        log.error("--command-period-s must be positive, got %s", args.command_period_s)
        return 2
    if not os.path.exists(CHROMIUM):
        log.error("the soak needs Debian's chromium at %s", CHROMIUM)
        return 2
    run_s = args.minutes * 60.0
    sample_s = args.sample_s if args.sample_s else min(5.0, max(1.0, run_s / 60.0))
    warmup_s = args.warmup_s if args.warmup_s is not None else min(120.0, 0.1 * run_s)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    err = sys.stderr
    soak = _Soak(args, err)
    soak.sample_s = sample_s
    token = secrets.token_urlsafe(24)
    port = _free_tcp_port()
    base = f"http://127.0.0.1:{port}"
    drone = "drone1"
    # the demo's output pumps write every subprocess line to sys.stderr: send those to a file and keep
    # our own progress (and logging, which holds the original stream) on the real stderr
    proc_log_path = out / "processes.log"
    proc_log = open(proc_log_path, "w", buffering=1)
    sys.stderr = proc_log
    procs: list = []
    stop = threading.Event()
    api: _Api | None = None
    try:
        ns = _demo_args(args, port, out)
        ns.drone_id = drone
        procs, _url = start_processes(ns, token)
        soak.say(f"started {', '.join(f'{n} (pid {p.pid})' for n, p in procs)}; their output: {proc_log_path}")
        api = _Api(base, token, drone)

        def ready() -> bool:
            soak.maybe_sample(procs)
            soak.note_state(s := api.mission_state())
            return s in ("IDLE", "LANDED") or any(p.poll() is not None for _, p in procs)

        if not _wait(ready, args.startup_timeout_s) or any(p.poll() is not None for _, p in procs):
            soak.say("the system did not come up (no IDLE mission state)")
            return 1
        soak.say("system up (IDLE); attaching the browser")
        return _soak_with_browser(args, soak, procs, api, base, token, drone, stop, run_s, sample_s, warmup_s, out)
    finally:
        stop.set()
        try:
            if api is not None:
                api.close()
            stop_processes(procs)
        finally:
            sys.stderr = err
            proc_log.close()
        if not args.keep_log:  # about 10 MB/s of raw frames: a 30 minute soak leaves ~20 GB behind
            for f in (out / "missions").glob("*.mcap"):
                f.unlink(missing_ok=True)


def _soak_with_browser(args, soak: _Soak, procs, api: _Api, base: str, token: str, drone: str,
                       stop: threading.Event, run_s: float, sample_s: float, warmup_s: float, out: Path) -> int:
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=list(LAUNCH_ARGS))
        try:
            page = browser.new_page(viewport={"width": 1400, "height": 1000})
            page.set_default_timeout(30000)
            page.goto(f"{base}/?token={token}&drone={drone}" + ("" if args.with_3d else "&3d=0"))
            page.wait_for_function("window.gs && window.gs.frames > 3")
            soak.say(f"browser drawing frames ({page.evaluate('window.gs.frames')})")
            if args.mode == "hover":
                if not _take_off(soak, api, procs, args.startup_timeout_s):
                    return 1
            soak.t_steady = time.monotonic()
            soak.frames_at_steady = int(page.evaluate("window.gs.frames"))
            mission_thread = None
            if args.mode == "mission":
                mission_thread = threading.Thread(target=_mission_loop, args=(base, token, drone, soak, stop),
                                                  name="soak-mission", daemon=True)
                mission_thread.start()
            soak.say(f"steady state: soaking for {run_s / 60:.1f} min (warm-up {warmup_s:.0f} s, "
                     f"RSS every {sample_s:.1f} s, a command every {args.command_period_s:.1f} s)")
            rc = _loop(args, soak, procs, api, page, run_s, sample_s)
            stop.set()
            if mission_thread is not None:
                mission_thread.join(timeout=15)
        finally:
            browser.close()
    return _report(args, soak, run_s, warmup_s, out) or rc


def _take_off(soak: _Soak, api: _Api, procs, timeout_s: float) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        reply, error = api.command("takeoff")
        soak.commands.record("takeoff", reply, error)
        if reply and reply.get("accepted"):
            break
        time.sleep(1.0)
    else:
        soak.say("take-off was never accepted")
        return False

    def airborne() -> bool:
        soak.maybe_sample(procs)
        soak.note_state(s := api.mission_state())
        return s in HOVER_STATES or any(p.poll() is not None for _, p in procs)

    if not _wait(airborne, timeout_s, 0.25) or any(p.poll() is not None for _, p in procs):
        soak.say(f"the drone did not reach SEARCH/AWAIT_TARGET (states {' → '.join(soak.states)})")
        return False
    soak.say(f"airborne ({soak.states[-1]})")
    return True


def _hover_command(state: str | None, battery_pct: float | None = None, *, min_takeoff_battery_pct: float = 50.0) -> str:
    """Next command of the hover soak: RESUME when holding, HOLD when hovering, TAKEOFF on the ground
    while the battery allows a flight, else a command the drone must reject with an ack (HOLD on the
    ground, START_DESCENT without a target)."""
    if state == "HOLD":
        return "resume"
    if state in HOVER_STATES:
        return "hold"
    if state in ("IDLE", "LANDED"):
        if battery_pct is not None and battery_pct >= min_takeoff_battery_pct:
            return "takeoff"
        return "hold"
    return "start_descent"


def _loop(args, soak: _Soak, procs, api: _Api, page, run_s: float, sample_s: float) -> int:
    end = soak.t_steady + run_s
    next_cmd = next_sample = next_progress = time.monotonic()
    last_frames, last_frames_t = soak.frames_at_steady, time.monotonic()
    rc = 0
    while time.monotonic() < end:
        now = time.monotonic()
        for name, p in procs:
            if p.poll() is not None and not any(e.startswith(name) for e in soak.exits):
                soak.exits.append(f"{name} exited with {p.returncode}")
                soak.say(f"{name} EXITED with {p.returncode}; stopping the soak")
                rc = 1
        if rc:
            break
        if now >= next_cmd:
            next_cmd += args.command_period_s
            if args.mode == "hover":
                full = api.state()
                st = _mission_state(full)
                soak.note_state(st)
                soak.battery_pct = _battery_pct(full) if full else soak.battery_pct
                name = _hover_command(st, soak.battery_pct, min_takeoff_battery_pct=args.min_takeoff_battery_pct)
            else:
                full = api.state()
                st = _mission_state(full)
                soak.note_state(st)
                soak.battery_pct = _battery_pct(full) if full else soak.battery_pct
                name = "start_descent"
            if st is not None and st not in GROUND_STATES:
                soak.airborne_s += args.command_period_s
            reply, error = api.command(name)
            soak.commands.record(name, reply, error)
            if reply is not None:
                soak.note_state(reply.get("state"))
        if now >= next_sample:
            next_sample += sample_s
            soak.sample(procs)
            try:
                soak.frames = int(page.evaluate("window.gs.frames"))
            except Exception as exc:  # the page crashed or hung: count it, keep soaking the rest
                log.warning("reading the page failed: %s", exc)
            if soak.frames > last_frames:
                last_frames, last_frames_t = soak.frames, now
            elif now - last_frames_t > 5.0:
                soak.frame_stalls += 1
                soak.say(f"the browser drew no frame for {now - last_frames_t:.0f} s")
                last_frames_t = now
        if now >= next_progress:
            next_progress += 10.0
            row = soak.samples[-1] if soak.samples else {}
            mem = ", ".join(f"{n} {row[n] / 1024:.0f}" for n in PROCESS_NAMES if row.get(n))
            batt = "?" if soak.battery_pct is None else f"{soak.battery_pct:.0f} %"
            c = soak.commands
            soak.say(f"state {soak.states[-1] if soak.states else '?'} (battery {batt}); commands {c.sent} sent, {c.acked} acked, "
                     f"{c.lost} lost; frames {soak.frames - soak.frames_at_steady}; RSS MiB: {mem}")
        time.sleep(0.1)  # the page runs its websocket on its own; page.evaluate above is our only call into it
    soak.sample(procs)
    return rc


def _report(args, soak: _Soak, run_s: float, warmup_s: float, out: Path) -> int:
    for r in soak.samples:   # setup samples come out negative
        r["t_s"] = r["mono"] - soak.t_steady
    times = [r["t_s"] for r in soak.samples]
    per: dict[str, Any] = {}
    totals: list[float | None] = []
    for r in soak.samples:
        vals = [r.get(n) for n in PROCESS_NAMES]
        totals.append(sum(vals) if all(v is not None for v in vals) else None)
    for name in PROCESS_NAMES + ("total",):
        series = totals if name == "total" else [r.get(name) for r in soak.samples]
        g = rss_growth(times, series, warmup_s=warmup_s)
        per[name] = {"start_mb": round(g.start_kb / 1024, 1), "end_mb": round(g.end_kb / 1024, 1),
                     "peak_mb": round(g.peak_kb / 1024, 1), "growth_pct": round(g.pct, 2) if g else None,
                     "samples": g.samples, **({"reason": g.reason} if not g else {})}
    total = per.pop("total")
    g = rss_growth(times, [r.get("browser_pss") for r in soak.samples], warmup_s=warmup_s)
    browser_pss = {"start_mb": round(g.start_kb / 1024, 1), "end_mb": round(g.end_kb / 1024, 1),
                   "growth_pct": round(g.pct, 2) if g else None}
    csv_path = out / "soak_rss.csv"
    with open(csv_path, "w", newline="") as f:
        w = csv.writer(f)
        cols = PROCESS_NAMES + ("browser_pss",)
        w.writerow(["t_s"] + [f"{n}_kb" for n in cols])
        for r in soak.samples:
            w.writerow([f"{r['t_s']:.2f}"] + ["" if r.get(n) is None else r[n] for n in cols])
    plot_path = out / "soak_rss.png"
    try:
        _plot(soak.samples, per, warmup_s, plot_path)
    except Exception as exc:  # no plot is no reason to lose the figures
        log.warning("could not write the plot: %s", exc)
        plot_path = None
    c = soak.commands
    steady_s = max(0.0, times[-1]) if times else 0.0
    frames = soak.frames - soak.frames_at_steady
    growth = total["growth_pct"]
    result = {
        "minutes": round(steady_s / 60.0, 2),
        "minutes_requested": args.minutes,
        "mode": args.mode,
        "warmup_s": round(warmup_s, 1),
        "rss_growth_pct": growth,
        "rss_start_mb": total["start_mb"],
        "rss_end_mb": total["end_mb"],
        "rss_growth_pct_worst_process": max((v["growth_pct"] for v in per.values() if v["growth_pct"] is not None),
                                            default=None),
        "per_process": per,
        "browser_pss": browser_pss,
        "commands_sent": c.sent,
        "commands_acked": c.acked,
        "commands_accepted": c.accepted,
        "commands_rejected": c.rejected,
        "commands_lost": c.lost,
        "lost_reasons": c.lost_reasons,
        "command_rtt_ms_median": round(statistics.median(c.rtt_ms), 1) if c.rtt_ms else None,
        "command_rtt_ms_max": round(max(c.rtt_ms), 1) if c.rtt_ms else None,
        "frames_drawn": frames,
        "frames_per_s": round(frames / steady_s, 2) if steady_s > 0 else None,
        "browser_stalls": soak.frame_stalls,
        "states_seen": soak.states[-50:],
        "airborne_min": round(soak.airborne_s / 60.0, 1),
        "battery_pct_end": soak.battery_pct,
        "missions_ok": soak.missions_ok,
        "missions_failed": soak.missions_failed,
        "process_exits": soak.exits,
        "target_met": bool(growth is not None and growth <= args.max_growth_pct and c.lost == 0 and not soak.exits),
        "recording": not args.no_record,
        "mission_log_mb": round(sum(f.stat().st_size for f in (out / "missions").glob("*.mcap")) / 2**20, 1)
        if (out / "missions").is_dir() else 0.0,
        "plot": str(plot_path) if plot_path else None,
        "samples_csv": str(csv_path),
    }
    with open(out / "soak.json", "w") as f:
        json.dump(result, f, indent=2)
    if args.json:
        print(json.dumps(result), flush=True)
    else:
        lines = [f"soak {result['minutes']:.1f} min ({args.mode}): total RSS {total['start_mb']} → {total['end_mb']} MiB "
                 f"({_pct(growth)}), target ≤ {args.max_growth_pct:g} %: {'met' if result['target_met'] else 'NOT met'}"]
        for n, v in per.items():
            lines.append(f"  {n:14s} {v['start_mb']:8.1f} → {v['end_mb']:8.1f} MiB  {_pct(v['growth_pct'])}")
        lines.append(f"  browser PSS    {browser_pss['start_mb']:8.1f} → {browser_pss['end_mb']:8.1f} MiB  "
                     f"{_pct(browser_pss['growth_pct'])}")
        lines.append(f"  commands: {c.sent} sent, {c.acked} acked ({c.accepted} accepted, {c.rejected} rejected), {c.lost} lost")
        lines.append(f"  browser: {frames} frames drawn ({result['frames_per_s']} /s), {soak.frame_stalls} stalls")
        if result["recording"]:
            lines.append(f"  mission log: {result['mission_log_mb']} MiB recorded"
                         + ("" if args.keep_log else " (deleted: --keep-log keeps it)"))
        if args.mode == "mission":
            lines.append(f"  missions: {soak.missions_ok} complete, {soak.missions_failed} failed")
        lines.append(f"  plot: {result['plot']}; samples: {csv_path}")
        print("\n".join(lines), flush=True)
    return 1 if soak.exits else 0


def _pct(v: float | None) -> str:
    return "n/a" if v is None else f"{v:+.1f} %"


def _plot(samples: list[dict[str, Any]], per: Mapping[str, Mapping[str, Any]], warmup_s: float, path: Path) -> None:
    """RSS over time: MiB per process and the total (top); each process relative to its steady start (bottom)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    nan = float("nan")
    t_min = [r["t_s"] / 60.0 for r in samples]
    fig, (ax, ax_pct) = plt.subplots(2, 1, figsize=(10, 8), sharex=True)
    try:
        for name in PROCESS_NAMES:
            mib = [nan if r.get(name) is None else r[name] / 1024 for r in samples]
            line, = ax.plot(t_min, mib, label=name)
            start = per.get(name, {}).get("start_mb") or 0.0
            if start > 0:
                ax_pct.plot(t_min, [100.0 * (v - start) / start for v in mib], label=name, color=line.get_color())
        totals = [sum(r[n] for n in PROCESS_NAMES) / 1024 if all(r.get(n) for n in PROCESS_NAMES) else nan
                  for r in samples]
        ax.plot(t_min, totals, label="total", color="black", linewidth=1.5)
        ax_pct.axhline(10.0, color="red", linewidth=0.8, label="+10 %")
        for a in (ax, ax_pct):
            a.axvline(0.0, color="grey", linestyle=":", label="steady start")
            a.axvline(warmup_s / 60.0, color="grey", linestyle="--", label="end of warm-up")
            a.grid(True, alpha=0.3)
            a.legend(loc="upper left", fontsize="small")
        ax.set_ylabel("RSS [MiB]")
        ax.set_title("sewerdrone soak: resident memory per process (browser: its process tree summed)")
        ax_pct.set_ylabel("RSS vs. steady start [%]")
        ax_pct.set_xlabel("time since steady start [min]")
        fig.tight_layout()
        fig.savefig(path, dpi=100)
    finally:
        plt.close(fig)
