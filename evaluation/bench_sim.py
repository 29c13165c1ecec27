"""``sewerdrone bench sim``: the simulator's real-time factor in headless fast mode.

Both cameras render at their default rates (tracking 30 Hz, ToF 15 Hz) while a minimal MAVLink
client in this process flies the sim vehicle through its autopilot as the onboard bridge would
(setpoints streaming at 20 Hz, OFFBOARD, arm, take off to 2 m, a 2 m square, then over the scene's first
shaft and down it to 1.5 m below the street, back up, and the square again), everything on the
simulated clock. The real-time factor is simulated seconds per wall second, measured over
windows of ``--window`` simulated seconds; the median over the windows is reported, with the mean
time of each part (vehicle, autopilot, rendering, publishing). Progress goes to stderr; ``--json``
prints one JSON object on stdout.

Only the simulator is measured: images are encoded as for Zenoh and published on an in-process link
whose one raw subscriber only counts the bytes (no decoding). The MAVLink client stands in for the
onboard bridge (another process on the drone); it runs in this process at its own 20 Hz cadence and is
not product code (:class:`OffboardClient`, not :mod:`onboard.mavlink_bridge`). Its time (wall and CPU,
timed around each of its updates) is taken out of the real-time factors and reported apart
(``client``: its CPU seconds per simulated second, and the factors with it, ``real_time_factor_with_client``
and ``real_time_factor_cpu_with_client``); the simulator's own MAVLink work (packing, sending and
parsing on its side of the UDP link) stays in.
On a loaded machine the wall-clock factor depends on how much of the core the process gets, so the
result also gives ``real_time_factor_cpu`` (simulated seconds per CPU second of this process less the
client's, median over the windows) and the CPU time per rendered frame (``time.thread_time``). ``native`` says
whether the renderers ran the C kernels of ``sim/native/render.c`` (false: the slower NumPy/OpenCV
fallback, e.g. with ``SEWERDRONE_NO_NATIVE=1`` or without a compiler; ``native_missing`` says why).

So that figures from different machines compare, the result names the CPU (``cpu_model``, from
``/proc/cpuinfo``), the load average before and after the run (``load_avg``: other processes share the
cores) and the CPU seconds per simulated second (``cpu_s_per_sim_s``, the whole process). Windows the
vehicle spent wholly below the street are also reported apart (``real_time_factor_in_shaft``,
``..._cpu_in_shaft``): there every tracking pixel is ray-cast.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import math
import os
import socket
import statistics
import sys
import time

log = logging.getLogger(__name__)

from sewerdrone.memory import STEADY_FRAMES_MMAP_THRESHOLD_BYTES as MMAP_THRESHOLD_BYTES  # noqa: E402  (see memory.py)


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--duration", type=float, default=60.0, metavar="S", help="simulated seconds (default: %(default)s)")
    parser.add_argument("--window", type=float, default=5.0, metavar="S", help="window of the real-time factor (default: %(default)s)")
    parser.add_argument("--seed", type=int, default=None, metavar="N", help="a random scene (default: the demo scene)")
    parser.add_argument("--tof-rate", type=float, default=15.0, metavar="HZ", help="ToF rate (default: %(default)s)")
    parser.add_argument("--cores", type=int, default=1, metavar="N",
                        help="pin to N CPU cores and use N OpenCV threads (0 = no pinning; default: %(default)s)")
    parser.add_argument("--no-client", action="store_true", help="no MAVLink client: the vehicle only idles on the ground")


class OffboardClient:
    """A minimal bridge-like MAVLink client driven by the simulated clock (for the benchmark).

    Streams position setpoints at 20 Hz from the first heartbeat, asks for OFFBOARD after 1.5 s of
    streaming, arms, climbs to 2 m and flies a 2 m square at 2 m altitude.
    """

    SQUARE_ENU = ((0.0, 0.0), (2.0, 0.0), (2.0, 2.0), (0.0, 2.0))
    SETPOINT_PERIOD_S = 0.05
    LEG_S = 6.0  # per side of the square
    SHAFT_BOTTOM_M = -1.5  # how far down the shaft (map z)
    SHAFT_SPEED_M_S = 0.5  # descent and climb
    SHAFT_HOLD_S = 3.0  # above the opening, and at the bottom

    def __init__(self, url: str, shaft_xy: tuple[float, float] | None = None) -> None:
        from sim.autopilot import mavlink_module

        mavutil = mavlink_module()
        self.ml = mavutil.mavlink
        self.conn = mavutil.mavlink_connection(url, source_system=255, source_component=190, dialect="common")
        self.connected = False
        self.mode = (0, 0)
        self.armed = False
        self.position_enu = (0.0, 0.0, 0.0)
        self._stream_start: float | None = None
        self._next_sp = 0.0
        self._next_cmd = 0.0
        self._next_hb = 0.0
        self._pattern_start: float | None = None
        self.shaft_xy = shaft_xy

    def target(self, now_s: float) -> tuple[float, float, float]:
        """The setpoint (ENU): the square once, then (with a shaft) over it, down, up, and again."""
        if self._pattern_start is None:
            return (0.0, 0.0, 2.0)
        square_s = self.LEG_S * len(self.SQUARE_ENU)
        travel = 2.0 - self.SHAFT_BOTTOM_M
        shaft_s = 2 * self.SHAFT_HOLD_S + 2 * travel / self.SHAFT_SPEED_M_S if self.shaft_xy is not None else 0.0
        t = (now_s - self._pattern_start) % (square_s + shaft_s)
        if t < square_s:
            x, y = self.SQUARE_ENU[int(t // self.LEG_S)]
            return (x, y, 2.0)
        t -= square_s
        sx, sy = self.shaft_xy
        if t < self.SHAFT_HOLD_S:  # over the opening
            return (sx, sy, 2.0)
        t -= self.SHAFT_HOLD_S
        down = travel / self.SHAFT_SPEED_M_S
        if t < down:
            return (sx, sy, 2.0 - self.SHAFT_SPEED_M_S * t)
        t -= down
        if t < self.SHAFT_HOLD_S:
            return (sx, sy, self.SHAFT_BOTTOM_M)
        t -= self.SHAFT_HOLD_S
        return (sx, sy, min(2.0, self.SHAFT_BOTTOM_M + self.SHAFT_SPEED_M_S * t))

    def update(self, now_s: float, true_position_m=None) -> None:
        """Read the autopilot's messages and send what is due. With ``true_position_m`` the
        setpoints are shifted by the estimate's drift (estimate − truth), so that the flight down the
        shaft follows its true axis (this client only drives the benchmark's flight)."""
        from sim.autopilot import decode_px4_custom_mode, ned_enu, yaw_ned_enu

        ml = self.ml
        while True:
            m = self.conn.recv_match(blocking=False)
            if m is None:
                break
            t = m.get_type()
            if t == "HEARTBEAT" and m.autopilot == ml.MAV_AUTOPILOT_PX4:
                self.connected = True
                self.mode = decode_px4_custom_mode(m.custom_mode)
                self.armed = bool(m.base_mode & ml.MAV_MODE_FLAG_SAFETY_ARMED)
            elif t == "LOCAL_POSITION_NED":
                self.position_enu = tuple(float(v) for v in ned_enu((m.x, m.y, m.z)))
        if not self.connected:
            return
        if now_s >= self._next_hb:
            self._next_hb = now_s + 1.0
            self.conn.mav.heartbeat_send(ml.MAV_TYPE_ONBOARD_CONTROLLER, ml.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        if now_s >= self._next_sp - 1e-6:
            self._next_sp = now_s + self.SETPOINT_PERIOD_S
            if self._stream_start is None:
                self._stream_start = now_s
            tx, ty, tz = self.target(now_s)
            if true_position_m is not None and self.armed:
                tx += self.position_enu[0] - float(true_position_m[0])
                ty += self.position_enu[1] - float(true_position_m[1])
            n = ned_enu((tx, ty, tz))
            self.conn.mav.set_position_target_local_ned_send(
                0, 1, 1, ml.MAV_FRAME_LOCAL_NED, 0b0000_1001_1111_1000, n[0], n[1], n[2], 0, 0, 0, 0, 0, 0, yaw_ned_enu(0.0), 0
            )
        if self._stream_start is not None and now_s - self._stream_start > 1.5 and now_s >= self._next_cmd:
            self._next_cmd = now_s + 0.5
            if self.mode != (6, 0):
                self.conn.mav.command_long_send(1, 1, ml.MAV_CMD_DO_SET_MODE, 0, ml.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6, 0, 0, 0, 0, 0)
            elif not self.armed:
                self.conn.mav.command_long_send(1, 1, ml.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
        if self._pattern_start is None and self.armed and self.position_enu[2] > 1.8:
            self._pattern_start = now_s

    def close(self) -> None:
        self.conn.close()


class _CpuTimed:
    """A renderer proxy that adds up the CPU time (this thread) of its frames."""

    def __init__(self, renderer) -> None:
        self.renderer = renderer
        self.cpu_s: list[float] = []
        if _takes_out(renderer):  # let the runner hand the renderer its payload to draw into
            self.render = self._render_out

    def render(self, T_map_optical):
        t0 = time.thread_time()
        out = self.renderer.render(T_map_optical)
        self.cpu_s.append(time.thread_time() - t0)
        return out

    def _render_out(self, T_map_optical, *, out=None):
        t0 = time.thread_time()
        img = self.renderer.render(T_map_optical, out=out)
        self.cpu_s.append(time.thread_time() - t0)
        return img


def _takes_out(renderer) -> bool:
    import inspect

    try:
        return "out" in inspect.signature(renderer.render).parameters
    except (AttributeError, TypeError, ValueError):
        return False


def _ms_stats(seconds: list[float]) -> dict:
    if not seconds:
        return {"median": 0.0, "mean": 0.0, "p90": 0.0}
    ms = sorted(1e3 * v for v in seconds)
    return {"median": round(statistics.median(ms), 3), "mean": round(statistics.fmean(ms), 3), "p90": round(ms[int(0.9 * (len(ms) - 1))], 3)}


def _cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo``), as the evaluation reports it."""
    try:
        from evaluation.evaluate import cpu_model
    except ImportError:  # pragma: no cover - the evaluation's own imports failing
        import platform

        return platform.processor() or platform.machine()
    return cpu_model()


def _load_avg() -> list[float] | None:
    """The 1, 5 and 15 minute load averages (None where the OS has none)."""
    try:
        return [round(v, 2) for v in os.getloadavg()]
    except (AttributeError, OSError):
        return None


def _free_udp_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def _pin(cores: int) -> str:
    if cores <= 0:
        return "not pinned"
    import cv2

    cv2.setNumThreads(cores)
    try:
        avail = sorted(os.sched_getaffinity(0))
        os.sched_setaffinity(0, set(avail[:cores]))
        return f"pinned to CPU(s) {avail[:cores]}, {cores} OpenCV thread(s)"
    except (AttributeError, OSError) as exc:
        return f"could not pin ({exc}); {cores} OpenCV thread(s)"


def run(args: argparse.Namespace) -> int:
    from sewerdrone import native
    from sewerdrone.link import InMemoryLink
    from sim import scenario
    from sim.cameras import native_renderers
    from sim.runner import SimCameras, SimRunner, SimSettings

    if not (args.duration > 0 and 0 < args.window <= args.duration):
        print("sewerdrone bench sim: need --duration > 0 and 0 < --window ≤ --duration", file=sys.stderr)
        return 2
    pinning = _pin(int(args.cores))
    world = scenario.random_scenario(args.seed) if args.seed is not None else scenario.default_scenario()
    port = _free_udp_port()
    shaft_xy = None
    if world.shafts:  # the middle of its free space (clear of the ladder)
        shaft_xy = tuple(float(v) for v in world.shafts[0].safe_zone(0.5).center_xy_m)
    client = None if args.no_client else OffboardClient(f"udpin:127.0.0.1:{port}", shaft_xy=shaft_xy)
    link = InMemoryLink()
    received = {"n": 0, "bytes": 0}

    def on_payload(_k: str, payload: bytes) -> None:  # encoded as for Zenoh; decoding is the receiver's cost
        received["n"] += 1
        received["bytes"] += len(payload)

    link.subscribe_raw("sewerdrone/bench/**", on_payload)
    settings = SimSettings(mavlink_url=f"udpout:127.0.0.1:{port}", tof_rate_hz=float(args.tof_rate), seed=args.seed or 0)
    cameras = SimCameras.default(world, settings)
    tracking, tof = _CpuTimed(cameras.tracking), _CpuTimed(cameras.tof)
    cameras = dataclasses.replace(cameras, tracking=tracking, tof=tof)
    runner = SimRunner(world, link, "bench", settings=settings, cameras=cameras)
    kernels = "native C kernels" if native_renderers() else f"NumPy/OpenCV fallback renderers ({native.why_missing('sim._render_c')})"
    print(f"bench sim: {pinning}; {kernels}; {args.duration:.0f} s simulated in windows of {args.window:.0f} s", file=sys.stderr)
    windows: list[float] = []  # the simulator's own (the client's time taken out)
    windows_cpu: list[float] = []
    windows_with_client: list[float] = []
    windows_cpu_with_client: list[float] = []
    in_shaft: list[bool] = []  # per window: wholly below the street
    max_z, min_z = 0.0, 0.0
    load0 = _load_avg()
    try:
        on_step = None
        client_time = [0.0, 0.0]  # the client's wall and CPU seconds (this thread), over the run
        if client is not None:
            due = [0.0]

            def on_step(r: SimRunner) -> None:
                # the bridge's own cadence: it reads and streams at 20 Hz
                if r.sim_time_s >= due[0] - 1e-6:
                    due[0] = r.sim_time_s + client.SETPOINT_PERIOD_S
                    w0, c0 = time.perf_counter(), time.thread_time()
                    client.update(r.sim_time_s, r.vehicle.true_state.position_m)
                    client_time[1] += time.thread_time() - c0
                    client_time[0] += time.perf_counter() - w0
                    top[0] = max(top[0], float(r.vehicle.true_state.position_m[2]))

        top = [0.0]  # the highest the body was in this window
        elapsed = 0.0
        wall_total0, cpu_total0 = time.perf_counter(), time.process_time()
        while elapsed < args.duration - 1e-9:
            w = min(args.window, args.duration - elapsed)
            top[0] = float(runner.vehicle.true_state.position_m[2])
            cw0, cc0 = client_time
            wall0, cpu0 = time.perf_counter(), time.process_time()
            runner.run(w, realtime=False, on_step=on_step)
            wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
            elapsed += w
            windows_with_client.append(w / wall if wall > 0 else math.inf)
            windows_cpu_with_client.append(w / cpu if cpu > 0 else math.inf)
            wall, cpu = wall - (client_time[0] - cw0), cpu - (client_time[1] - cc0)  # the simulator alone
            windows.append(w / wall if wall > 0 else math.inf)
            windows_cpu.append(w / cpu if cpu > 0 else math.inf)
            z = runner.vehicle.true_state.position_m[2]
            max_z, min_z = max(max_z, z), min(min_z, z)
            in_shaft.append(client is not None and max(top[0], z) < 0.0)
            print(
                f"bench sim: t={elapsed:5.1f} s  rtf={windows[-1]:5.1f}×  cpu-rtf={windows_cpu[-1]:5.1f}×  z={z:4.2f} m  "
                f"mode={runner.autopilot.status().mode} armed={runner.autopilot.armed}",
                file=sys.stderr,
            )
        wall_total, cpu_total = time.perf_counter() - wall_total0, time.process_time() - cpu_total0
        stats = runner.stats()
        ap = runner.autopilot.status()
    finally:
        runner.close()
        if client is not None:
            client.close()
        link.close()
    client_s = wall_total - stats.step_wall_s
    parts = {k: round(v, 3) for k, v in sorted(stats.timings_ms.items())}
    share = {k: round(v / wall_total, 3) for k, v in sorted(stats.totals_s.items())}
    share["client_and_loop"] = round(max(0.0, client_s) / wall_total, 3)
    shaft_w = [v for v, b in zip(windows, in_shaft) if b]
    shaft_c = [v for v, b in zip(windows_cpu, in_shaft) if b]
    result = {
        "real_time_factor": round(statistics.median(windows), 2),
        "real_time_factor_min": round(min(windows), 2),
        "real_time_factor_overall": round(stats.sim_time_s / (wall_total - client_time[0]), 2),
        "real_time_factor_cpu": round(statistics.median(windows_cpu), 2),
        "real_time_factor_with_client": round(statistics.median(windows_with_client), 2),
        "real_time_factor_cpu_with_client": round(statistics.median(windows_cpu_with_client), 2),
        # the benchmark's stand-in for the onboard bridge, timed apart (not product code: see the docstring)
        "client": {
            "what": "evaluation.bench_sim.OffboardClient (benchmark stand-in for the onboard bridge, not product code), "
                    "in this process; its time is not in real_time_factor*, only in *_with_client and cpu_s_per_sim_s",
            "in_process": client is not None,
            "cpu_s_per_sim_s": round(client_time[1] / stats.sim_time_s, 4) if stats.sim_time_s > 0 else None,
            "wall_seconds": round(client_time[0], 3),
        },
        "real_time_factor_in_shaft": round(statistics.median(shaft_w), 2) if shaft_w else None,
        "real_time_factor_cpu_in_shaft": round(statistics.median(shaft_c), 2) if shaft_c else None,
        "windows_in_shaft": len(shaft_w),
        "cpu_s_per_sim_s": round(cpu_total / stats.sim_time_s, 4) if stats.sim_time_s > 0 else None,
        "sim_cpu_s_per_sim_s": round((cpu_total - client_time[1]) / stats.sim_time_s, 4) if stats.sim_time_s > 0 else None,
        "cpu_model": _cpu_model(),
        "cpu_count": os.cpu_count(),
        "load_avg": {"before": load0, "after": _load_avg()},
        "sim_seconds": round(stats.sim_time_s, 2),
        "wall_seconds": round(wall_total, 2),
        "cpu_seconds": round(cpu_total, 2),
        "cpu_share_of_wall": round(cpu_total / wall_total, 3) if wall_total > 0 else 0.0,
        "tracking_cpu_ms": _ms_stats(tracking.cpu_s),
        "tof_cpu_ms": _ms_stats(tof.cpu_s),
        "windows": len(windows),
        "tracking_hz": round(stats.tracking_frames / stats.sim_time_s, 2),
        "tof_hz": round(stats.tof_frames / stats.sim_time_s, 2),
        "tracking_frames": stats.tracking_frames,
        "tof_frames": stats.tof_frames,
        "messages_published": received["n"],
        "published_megabytes": round(received["bytes"] / 1e6, 1),
        "part_ms_per_call": parts,
        "part_share_of_wall": share,
        "collisions": stats.collisions,
        "flew": bool(max_z > 1.5),
        "min_z_m": round(min_z, 2),
        "final_mode": ap.mode,
        "pinning": pinning,
        # whether the renderers ran the C kernels (sim/native/render.c) or the NumPy/OpenCV fallback
        "native": bool(getattr(cameras.tracking.renderer, "native", False) and getattr(cameras.tof.renderer, "native", False)),
        "native_missing": "" if native_renderers() else (native.why_missing("sim._render_c") or "kernels incomplete"),
    }
    if args.json:
        print(json.dumps(result))
    else:
        print(f"real-time factor (median of {len(windows)} windows): {result['real_time_factor']}×")
        for k, v in result.items():
            if k != "real_time_factor":
                print(f"  {k}: {v}")
    return 0
