"""The HTML report of one mission log: plots (matplotlib, Agg, embedded PNG) and the mission's numbers.

Plots: the x–y path to the manhole, altitude over time (mission states shaded), the 3D descent path
with the shaft and its safe zone, lateral deviation from the shaft axis against depth, detection rate
over time, and stream latencies (capture → recorder per stream, and the nodes' own health reports).

The shaft axis is the median of the accepted shaft estimates, else the mission's target, else the
median centre of the confirmed manholes; its diameter the median detected manhole diameter (or twice
the shaft radius). The safe zone is the disc the drone's centre can use without touching the wall:
radius = shaft radius − half the drone's width (thesis §5: "the available movement space for the
drone's centre").
"""

from __future__ import annotations

import base64
import html
import io
import logging
import math
import os
import time
from collections import defaultdict
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from sewerdrone import messages as m
from sewerdrone.airframe import AIRFRAME
from sewerdrone.errors import DecodeError

log = logging.getLogger(__name__)

DEFAULT_MANHOLE_DIAMETER_M = 0.7
#: Types decoded for the report (frames are only counted, never decoded).
_DECODED = ("VehicleState", "MissionState", "Detections", "DescentPlan", "ShaftEstimate", "SimTruth", "Health", "LogEvent")
_STATE_COLORS = {
    "TAKEOFF": "#9ecae1", "SEARCH": "#c6dbef", "AWAIT_TARGET": "#fdd0a2", "APPROACH": "#fdae6b", "ALIGN": "#fd8d3c",
    "DESCEND": "#a1d99b", "AT_BOTTOM": "#74c476", "ASCEND": "#c7e9c0", "HOLD": "#fcbba1", "ABORT": "#fb6a4a",
    "FAILSAFE": "#de2d26", "RETURN": "#dadaeb", "LAND": "#bcbddc",
}


@dataclass(frozen=True)
class MissionNumbers:
    """The mission's numbers (NaN where the log does not say)."""

    drone_id: str
    start_ns: int
    duration_s: float
    messages: int
    states: tuple[tuple[str, float, float], ...]  # (state, start s, duration s)
    shaft_axis_xy_m: tuple[float, float] | None
    shaft_diameter_m: float
    safe_zone_radius_m: float
    descent_samples: int
    max_lateral_deviation_m: float
    rms_lateral_deviation_m: float
    outside_safe_zone_s: float
    deepest_z_m: float
    collisions: int
    detection_frames: int
    frames_with_manhole: int
    tracking_frames: int
    plans: int
    plans_ok: int
    latency_ms_p50: dict = field(default_factory=dict)
    lateral_reference: str = "ToF-fitted axis"  # sewerdrone.metrics: "true axis" when the log holds the simulator's truth


@dataclass(frozen=True)
class ReportResult:
    """The report written; falsy (``ok`` False) with ``reason`` when the log has nothing to show."""

    ok: bool
    reason: str
    output: str
    numbers: MissionNumbers | None
    plots: tuple[str, ...] = ()

    def __bool__(self) -> bool:
        return self.ok


@dataclass
class _Series:
    vehicle: list = field(default_factory=list)  # (t_ns, x, y, z)
    states: list = field(default_factory=list)  # (t_ns, state)
    detections: list = field(default_factory=list)  # (t_ns, n_manholes, confirmed centres, diameters)
    plans: list = field(default_factory=list)  # (t_ns, ok)
    shafts: list = field(default_factory=list)  # (axis x, y, radius)
    targets: list = field(default_factory=list)  # (x, y)
    truth: list = field(default_factory=list)  # (t_ns, x, y, z, collisions)
    health: dict = field(default_factory=lambda: defaultdict(list))  # stream → [(t_ns, latency_ms)]
    arrival: dict = field(default_factory=lambda: defaultdict(list))  # suffix → [latency_ms]
    tracking_times: list = field(default_factory=list)
    logs: list = field(default_factory=list)  # (t_ns, level, node, text)
    meta: dict = field(default_factory=dict)  # the log's metadata records, merged


def _load(path: str | os.PathLike) -> tuple[_Series, Any, str]:
    from groundstation.logs.index import LogIndex

    s = _Series()
    drones = defaultdict(int)
    with LogIndex(path) as idx:
        start = idx.start_ns
        for md in getattr(idx, "metadata", {}).values():
            s.meta.update(md)
        for cid, ch in idx.channels.items():
            pos = idx.channel_positions(cid)
            if not len(pos):
                continue
            try:
                drone = m.drone_id_of(ch.topic)
                suffix = ch.topic.split("/", 2)[2]
            except ValueError:
                continue
            drones[drone] += len(pos)
            if ch.type_name == "Image":
                if suffix == m.Keys.TRACKING_IMAGE:
                    s.tracking_times.extend(int(t) for t in idx.times_ns[pos])
                # capture → recorder latency from the publish (receive) times, without decoding frames
                lat = []
                for i in pos[:: max(1, len(pos) // 2000)]:
                    _c, rec = idx.read_record(int(i))  # times only: the frame is not rebuilt
                    lat.append((rec.publish_time - rec.log_time) / 1e6)
                s.arrival[suffix].extend(lat)
                continue
            if ch.type_name not in _DECODED:
                continue
            for i in pos:
                _c, t, pub, data = idx.read_full(int(i))
                try:
                    msg = m.decode(data)
                except DecodeError:
                    continue
                if hasattr(msg, "header") and msg.header.stamp_ns > 0 and len(s.arrival[suffix]) < 5000:
                    s.arrival[suffix].append((pub - t) / 1e6)
                _collect(s, t, msg)
        n = len(idx)
    drone = max(drones, key=drones.get) if drones else ""
    s.vehicle.sort()
    s.states.sort()
    s.detections.sort(key=lambda r: r[0])
    s.truth.sort()
    s.tracking_times.sort()
    return s, (start, n), drone


def _collect(s: _Series, t: int, msg: Any) -> None:
    if isinstance(msg, m.VehicleState):
        s.vehicle.append((t, *msg.position_m))
    elif isinstance(msg, m.MissionState):
        s.states.append((t, msg.state.value))
        if msg.target_m is not None:
            s.targets.append(msg.target_m[:2])
    elif isinstance(msg, m.Detections):
        conf = [mh.center_map_m[:2] for mh in msg.manholes if mh.confirmed]
        s.detections.append((t, len(msg.manholes), conf, [mh.diameter_m for mh in msg.manholes]))
    elif isinstance(msg, m.DescentPlan):
        s.plans.append((t, msg.ok))
    elif isinstance(msg, m.ShaftEstimate):
        if msg.ok and msg.radius_m > 0:
            s.shafts.append((msg.axis_xy_m[0], msg.axis_xy_m[1], msg.radius_m))
    elif isinstance(msg, m.SimTruth):
        s.truth.append((t, *msg.position_m, msg.collisions))
    elif isinstance(msg, m.Health):
        for st in msg.streams:
            if math.isfinite(st.latency_ms):
                s.health[f"{msg.node}/{st.name}"].append((t, st.latency_ms))
    elif isinstance(msg, m.LogEvent):
        s.logs.append((t, msg.level.value, msg.node, f"[{msg.event}] {msg.message}" if msg.event else msg.message))


def _state_spans(states: list, end_ns: int) -> list[tuple[str, int, int]]:
    spans = []
    for (t, st), nxt in zip(states, states[1:] + [(end_ns, None)]):
        if spans and spans[-1][0] == st:
            spans[-1] = (st, spans[-1][1], nxt[0])
        else:
            spans.append((st, t, nxt[0]))
    return spans


def _png(fig: Any) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90, bbox_inches="tight")
    import matplotlib.pyplot as plt

    plt.close(fig)
    return base64.b64encode(buf.getvalue()).decode("ascii")


def _shade_states(ax: Any, spans: list, t0: int) -> None:
    for st, a, b in spans:
        c = _STATE_COLORS.get(st)
        if c:
            ax.axvspan((a - t0) / 1e9, (b - t0) / 1e9, color=c, alpha=0.35, lw=0)


def _circle(ax: Any, xy: tuple[float, float], r: float, **kw: Any) -> None:
    a = np.linspace(0, 2 * np.pi, 100)
    ax.plot(xy[0] + r * np.cos(a), xy[1] + r * np.sin(a), **kw)


def build_report(path: str | os.PathLike, output: str | os.PathLike | None = None) -> ReportResult:
    """Write the HTML report of a mission log.

    Parameters
    ----------
    path : str or os.PathLike
        The MCAP mission log.
    output : str or os.PathLike, optional
        The HTML file; default ``<stem>.html`` beside the log (where the mission list finds it).

    Returns
    -------
    ReportResult
        With the numbers; falsy when the log has no vehicle state to plot.
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    from groundstation.logs.catalog import report_path_for

    out = os.fspath(output) if output is not None else str(report_path_for(path))
    s, (start, n_msgs), drone = _load(path)
    if not s.vehicle:
        return ReportResult(False, "the log has no vehicle state: nothing to plot", out, None)
    V = np.array(s.vehicle, dtype=float)
    t0 = int(s.vehicle[0][0]) if not start else start
    end = int(max(V[-1, 0], s.states[-1][0] if s.states else 0))
    tv = (V[:, 0] - t0) / 1e9
    spans = _state_spans(s.states, end)

    # The shaft: axis and diameter.
    if s.shafts:
        sh = np.array(s.shafts)
        axis = (float(np.median(sh[:, 0])), float(np.median(sh[:, 1])))
    elif s.targets:
        tg = np.array(s.targets)
        axis = (float(np.median(tg[:, 0])), float(np.median(tg[:, 1])))
    else:
        conf = [c for _t, _n, cs, _d in s.detections for c in cs]
        axis = (float(np.median([c[0] for c in conf])), float(np.median([c[1] for c in conf]))) if conf else None
    diams = [d for _t, _n, _c, ds in s.detections for d in ds]
    if diams:
        diameter = float(np.median(diams))
    elif s.shafts:
        diameter = 2.0 * float(np.median(np.array(s.shafts)[:, 2]))
    else:
        diameter = DEFAULT_MANHOLE_DIAMETER_M
    safe_r = max(diameter / 2 - AIRFRAME.radius_m, 0.0)  # the body's centre, the airframe at any yaw

    # The descent: samples in DESCEND / AT_BOTTOM (else below street level).
    desc_states = {"DESCEND", "AT_BOTTOM"}
    in_desc = np.zeros(len(V), bool)
    for st, a, b in spans:
        if st in desc_states:
            in_desc |= (V[:, 0] >= a) & (V[:, 0] < b)
    if not in_desc.any():
        in_desc = V[:, 3] < 0
    dev = np.hypot(V[:, 1] - axis[0], V[:, 2] - axis[1]) if axis is not None else np.full(len(V), np.nan)
    d_dev = dev[in_desc]
    dt = np.diff(V[:, 0], append=V[-1, 0]) / 1e9
    outside = float(np.sum(dt[in_desc][d_dev > safe_r])) if axis is not None and len(d_dev) else 0.0
    # one definition of the lateral deviation (sewerdrone.metrics): from the true axis when the log holds
    # the simulator's truth and the scene's axis (a mission recorded by `sewerdrone evaluate --record`),
    # else from the ToF-fitted axis of the vehicle's own estimate; the figure says which
    from sewerdrone.metrics import FITTED_AXIS, lateral_deviation

    dev_ref, dev_z = FITTED_AXIS, V[in_desc, 3]
    true_axis = s.meta.get("sim_safe_axis_xy_m")
    if s.truth and true_axis:
        import json

        Tr = np.array([r[:4] for r in s.truth], dtype=float)
        ta = np.asarray(json.loads(true_axis), dtype=float)
        top_r = float(s.meta.get("sim_top_radius_m", "nan"))
        # in the shaft as evaluate counts it: below the street, within the opening (+ 0.2 m); by the truth's
        # own positions, so the truth's and the states' clocks need not agree
        t_in = Tr[:, 3] < 0.0
        if math.isfinite(top_r):
            t_in &= np.hypot(Tr[:, 1] - ta[0], Tr[:, 2] - ta[1]) < top_r + 0.2
        if t_in.any():
            d_dev, dev_ref = lateral_deviation(Tr[t_in, 1:3], true_axis_xy_m=ta)
            dev_z = Tr[t_in, 3]
    elif axis is not None and len(d_dev):
        d_dev, dev_ref = lateral_deviation(V[in_desc, 1:3], fitted_axis_xy_m=axis)

    plots: dict[str, str] = {}
    # 1. x–y path to the manhole
    fig, ax = plt.subplots(figsize=(6, 5))
    ax.plot(V[:, 1], V[:, 2], "-", color="#3182bd", lw=1.2, label="vehicle (map)")
    ax.plot(V[0, 1], V[0, 2], "o", color="k", label="start")
    if axis is not None:
        _circle(ax, axis, diameter / 2, color="#e6550d", lw=2, label=f"manhole Ø {diameter * 1000:.0f} mm")
        _circle(ax, axis, safe_r, color="#31a354", lw=1, ls="--", label="safe zone")
        ax.plot(*axis, "x", color="#e6550d")
    ax.set_xlabel("x (m, east)")
    ax.set_ylabel("y (m, north)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend(loc="best", fontsize=8)
    ax.set_title("Path to the manhole (x–y)")
    plots["xy_path"] = _png(fig)

    # 2. altitude over time
    fig, ax = plt.subplots(figsize=(8, 3.5))
    _shade_states(ax, spans, t0)
    ax.plot(tv, V[:, 3], color="#3182bd", lw=1.2)
    ax.axhline(0.0, color="k", lw=0.8, ls=":")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("z (m, up; street = 0)")
    ax.set_title("Altitude over time (mission states shaded)")
    handles = [plt.Rectangle((0, 0), 1, 1, color=_STATE_COLORS[st], alpha=0.5) for st in dict.fromkeys(a for a, _b, _c in spans) if st in _STATE_COLORS]
    labels = [st for st in dict.fromkeys(a for a, _b, _c in spans) if st in _STATE_COLORS]
    if handles:
        ax.legend(handles, labels, fontsize=7, ncol=4, loc="best")
    plots["altitude"] = _png(fig)

    # 3. 3D descent path with the shaft and its safe zone
    fig = plt.figure(figsize=(6, 6))
    ax = fig.add_subplot(projection="3d")
    P = V[in_desc] if in_desc.any() else V
    ax.plot(P[:, 1], P[:, 2], P[:, 3], color="#3182bd", lw=1.5, label="descent path")
    if axis is not None:
        zb = min(float(np.min(V[:, 3])) - 0.5, -1.0)
        a = np.linspace(0, 2 * np.pi, 40)
        z = np.array([zb, 0.0])
        for r, col, alpha in ((diameter / 2, "#e6550d", 0.15), (safe_r, "#31a354", 0.25)):
            A, Z = np.meshgrid(a, z)
            ax.plot_surface(axis[0] + r * np.cos(A), axis[1] + r * np.sin(A), Z, color=col, alpha=alpha, linewidth=0)
        ax.plot([axis[0]] * 2, [axis[1]] * 2, [zb, 0.0], color="#e6550d", ls=":", lw=1)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("z (m)")
    ax.set_title("Descent path, shaft (red) and safe zone (green)")
    plots["descent_3d"] = _png(fig)

    # 4. lateral deviation against depth
    fig, ax = plt.subplots(figsize=(6, 4.5))
    if axis is not None and len(d_dev):
        ax.plot(d_dev * 1000, dev_z, color="#3182bd", lw=1.2, label=f"deviation from the {dev_ref}")
        ax.axvline(safe_r * 1000, color="#31a354", ls="--", label=f"safe zone {safe_r * 1000:.0f} mm")
        ax.axvline(diameter / 2 * 1000, color="#e6550d", label="wall")
    ax.set_xlabel("lateral deviation (mm)")
    ax.set_ylabel("z (m)")
    ax.legend(loc="best", fontsize=8)
    ax.set_title("Lateral deviation against depth")
    plots["deviation_depth"] = _png(fig)

    # 5. detection rate
    fig, ax = plt.subplots(figsize=(8, 3.5))
    _shade_states(ax, spans, t0)
    dur = max((end - t0) / 1e9, 1.0)
    # one-second bins, at most 2000 of them (a long log, or one whose clocks disagree, must not cost memory in
    # proportion to its time span); counts are scaled to "per second" whatever the bin width
    width = max(1.0, dur / 2000.0)
    bins = np.arange(0.0, dur + width, width)
    if s.tracking_times:
        tt = (np.array(s.tracking_times) - t0) / 1e9
        ax.hist(tt, bins=bins, weights=np.full(len(tt), 1.0 / width), histtype="step", color="#636363", label="tracking frames / s")
    if s.detections:
        td = (np.array([d[0] for d in s.detections]) - t0) / 1e9
        found = np.array([d[1] > 0 for d in s.detections])
        w = np.full(len(td), 1.0 / width)
        ax.hist(td, bins=bins, weights=w, histtype="step", color="#3182bd", label="detections / s")
        ax.hist(td[found], bins=bins, weights=w[found], histtype="stepfilled", alpha=0.4, color="#31a354", label="with a manhole / s")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("per second")
    ax.legend(loc="best", fontsize=8)
    ax.set_title("Detection rate")
    plots["detection_rate"] = _png(fig)

    # 6. stream latencies
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 3.8))
    names = sorted(k for k, v in s.arrival.items() if v)
    if names:
        ax1.boxplot([s.arrival[k] for k in names], orientation="horizontal", showfliers=False)
        ax1.set_yticks(range(1, len(names) + 1), names, fontsize=7)
    ax1.set_xlabel("capture → recorder (ms)")
    ax1.set_title("Stream latency at the recorder")
    for k, v in sorted(s.health.items()):
        a = np.array(v, dtype=float)
        ax2.plot((a[:, 0] - t0) / 1e9, a[:, 1], lw=1, label=k)
    ax2.set_xlabel("time (s)")
    ax2.set_ylabel("latency (ms)")
    ax2.set_title("Latency reported by the nodes")
    if s.health:
        ax2.legend(fontsize=7, loc="best")
    plots["latencies"] = _png(fig)

    # The shaft survey: the ToF frames fused in the shaft's frame (profile and deformation map).
    try:
        from groundstation.survey import survey_figure_png

        fig_survey = survey_figure_png(path)
        if fig_survey is not None:
            plots["survey"] = base64.b64encode(fig_survey[0]).decode()
    except Exception:  # the survey is an extra: it never costs the report
        log.exception("the shaft survey of %s failed", path)

    collisions = int(max((r[4] for r in s.truth), default=0))
    numbers = MissionNumbers(
        drone_id=drone,
        start_ns=t0,
        duration_s=(end - t0) / 1e9,
        messages=n_msgs,
        states=tuple((st, (a - t0) / 1e9, (b - a) / 1e9) for st, a, b in spans),
        shaft_axis_xy_m=axis,
        shaft_diameter_m=diameter,
        safe_zone_radius_m=safe_r,
        descent_samples=int(in_desc.sum()),
        max_lateral_deviation_m=float(np.max(d_dev)) if len(d_dev) and axis is not None else math.nan,
        rms_lateral_deviation_m=float(np.sqrt(np.mean(d_dev**2))) if len(d_dev) and axis is not None else math.nan,
        outside_safe_zone_s=outside,
        lateral_reference=dev_ref,
        deepest_z_m=float(np.min(V[:, 3])),
        collisions=collisions,
        detection_frames=len(s.detections),
        frames_with_manhole=sum(1 for d in s.detections if d[1] > 0),
        tracking_frames=len(s.tracking_times),
        plans=len(s.plans),
        plans_ok=sum(1 for _t, ok in s.plans if ok),
        latency_ms_p50={k: float(np.median(v)) for k, v in s.arrival.items() if v},
    )
    page = _html(os.path.basename(os.fspath(path)), numbers, plots, s.logs, t0)
    tmp = out + ".part"
    with open(tmp, "w", encoding="utf-8") as f:
        f.write(page)
    os.replace(tmp, out)
    return ReportResult(True, "", out, numbers, tuple(plots))


def _fmt_mm(x: float) -> str:
    return "–" if not math.isfinite(x) else f"{x * 1000:.0f} mm"


def _html(name: str, n: MissionNumbers, plots: dict[str, str], logs: list, t0: int) -> str:
    e = html.escape
    when = time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime(n.start_ns / 1e9))
    rows = [
        ("Drone", e(n.drone_id or "–")),
        ("Start", when),
        ("Duration", f"{n.duration_s:.1f} s"),
        ("Messages", f"{n.messages}"),
        ("Shaft axis (map)", "–" if n.shaft_axis_xy_m is None else f"({n.shaft_axis_xy_m[0]:.3f}, {n.shaft_axis_xy_m[1]:.3f}) m"),
        ("Manhole diameter", _fmt_mm(n.shaft_diameter_m)),
        ("Safe zone radius", _fmt_mm(n.safe_zone_radius_m)),
        (f"Max lateral deviation in the descent (from the {n.lateral_reference})", _fmt_mm(n.max_lateral_deviation_m)),
        (f"RMS lateral deviation in the descent (from the {n.lateral_reference})", _fmt_mm(n.rms_lateral_deviation_m)),
        ("Time outside the safe zone", f"{n.outside_safe_zone_s:.2f} s"),
        ("Deepest point", f"{n.deepest_z_m:.2f} m"),
        ("Collisions (simulator truth)", f"{n.collisions}"),
        ("Tracking frames / detections / with a manhole", f"{n.tracking_frames} / {n.detection_frames} / {n.frames_with_manhole}"),
        ("Descent plans (ok)", f"{n.plans} ({n.plans_ok})"),
    ]
    table = "\n".join(f"<tr><th>{k}</th><td>{v}</td></tr>" for k, v in rows)
    states = "\n".join(f"<tr><td>{e(st)}</td><td>{a:.1f} s</td><td>{d:.1f} s</td></tr>" for st, a, d in n.states)
    lat = "\n".join(f"<tr><td>{e(k)}</td><td>{v:.1f} ms</td></tr>" for k, v in sorted(n.latency_ms_p50.items()))
    titles = {
        "xy_path": "Path to the manhole (x–y)", "altitude": "Altitude over time", "descent_3d": "3D descent path, shaft and safe zone",
        "deviation_depth": "Lateral deviation against depth", "detection_rate": "Detection rate", "latencies": "Stream latencies",
        "survey": "Shaft survey: diameter against depth, and the wall's deviation from the fitted cylinder (depth × bearing)",
    }
    figs = "\n".join(
        f'<figure id="{k}"><img alt="{e(titles.get(k, k))}" src="data:image/png;base64,{v}"><figcaption>{e(titles.get(k, k))}</figcaption></figure>'
        for k, v in plots.items()
    )
    log_rows = "\n".join(
        f"<tr><td>{(t - t0) / 1e9:.1f} s</td><td>{e(lv)}</td><td>{e(node)}</td><td>{e(text)}</td></tr>" for t, lv, node, text in logs[:500]
    )
    return f"""<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>Mission report: {e(name)}</title>
<style>
body {{ font-family: system-ui, sans-serif; margin: 2em; color: #222; }}
table {{ border-collapse: collapse; margin: 1em 0; }} th, td {{ text-align: left; padding: 2px 12px; border-bottom: 1px solid #ddd; }}
figure {{ display: inline-block; margin: 1em; vertical-align: top; }} img {{ max-width: 100%; }}
figcaption {{ font-size: 0.9em; color: #555; }}
</style></head><body>
<h1>Mission report: {e(name)}</h1>
<h2>Numbers</h2><table id="numbers">{table}</table>
<h2>Mission states</h2><table id="states"><tr><th>state</th><th>from</th><th>for</th></tr>{states}</table>
<h2>Plots</h2>{figs}
<h2>Stream latency at the recorder (median)</h2><table id="latency">{lat}</table>
<h2>Events</h2><table id="events"><tr><th>t</th><th>level</th><th>node</th><th>event</th></tr>{log_rows}</table>
</body></html>
"""
