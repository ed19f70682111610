"""``mavswarm identify``: fly a short, safe excitation on one vehicle and fit its velocity response.

The flight (:func:`fly_excitation`): take off to the formation altitude, hover,
then velocity steps and reversals on the north and the east axis — small
ones (the linear range: the lag and the delay), large ones (the acceleration
limit), a diagonal one — and last a held-out north step that the fit never
sees, by which the fitted model is judged. Guards as in ``fly``: a box
around the starting point (the geofence, plus a slow return to the centre
between segments), lost telemetry (stop and hold), SIGINT/SIGTERM (hold, exit
128 + N); the altitude is held with the bridge's climb-rate rule.

The fit (:func:`fit_recording`): every candidate structure of
:mod:`mavswarm.vehicle_model` fitted to everything but the held-out step, the
one with the lowest BIC kept; 95 % confidence intervals; the residual; the
prediction error on the held-out step (RMS, as a fraction of the step).

Outputs (in ``--out``): ``recording.csv`` (every set-point and every velocity
sample), ``vehicle_model.yaml`` (a ``vehicle_model:`` section a scenario can
paste or ``extends:``), ``fit.json``, and ``identify.png`` (measured vs fitted).
"""

from __future__ import annotations

import csv
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from . import vehicle_model as vm
from .clock import Clock
from .vehicle import NotReady, Vehicle, VehicleError, wait_reading

__all__ = [
    "IdentifySettings",
    "Segment",
    "excitation",
    "Recording",
    "IdentifyAborted",
    "fly_excitation",
    "IdentifyResult",
    "fit_recording",
    "read_recording",
    "write_outputs",
    "parse_identify_section",
    "format_result",
    "fragment_yaml",
    "plot_fit",
]


class IdentifyAborted(Exception):
    """A guard stopped the excitation (the vehicle was told to hold); ``recording``: what was flown."""

    recording: "Recording | None" = None


@dataclass(frozen=True)
class IdentifySettings:
    """How the excitation is flown (the ``identify:`` section of a scenario; all optional).

    Attributes
    ----------
    altitude_m : float
        Flight altitude (default: the formation's).
    box_half_m : float
        Half-size of the square box around the starting point; leaving it aborts.
    small_step_m_s, large_step_m_s : float
        Step sizes of the linear-range and the acceleration-limit segments.
    hold_s : float
        How long each step is held (the large ones 1 s longer).
    heldout_step_m_s : float
        The held-out north step (not fitted; judged).
    rate_hz : float
        Set-point rate (default: the bridge's).
    lost_link_timeout_s : float
        No velocity telemetry for this long: stop and hold.
    """

    altitude_m: float = 10.0
    box_half_m: float = 40.0
    small_step_m_s: float = 1.0
    large_step_m_s: float = 4.0
    hold_s: float = 3.0
    heldout_step_m_s: float = 3.0
    rate_hz: float = 20.0
    lost_link_timeout_s: float = 1.0
    altitude_gain_1_s: float = 1.0
    speed_max_m_s: float = 10.0
    telemetry_rate_hz: float = 40.0


@dataclass(frozen=True)
class Segment:
    """One piece of the excitation: a set-point held for ``duration_s`` (``heldout``: not fitted)."""

    name: str
    duration_s: float
    vn_m_s: float
    ve_m_s: float
    heldout: bool = False


def excitation(s: IdentifySettings) -> list[Segment]:
    """The excitation: steps and reversals on both axes, a diagonal, then the held-out step.

    With the defaults it lasts 56 s; the displacement of each reversal pair is
    close to zero, the held-out step's about ``heldout * (hold + 2)`` m.
    """
    a, b, h = s.small_step_m_s, s.large_step_m_s, s.hold_s
    d = s.small_step_m_s * 2.0 / math.sqrt(2.0)
    return [
        Segment("hover", 2.0, 0.0, 0.0),
        Segment("north +small", h, a, 0.0), Segment("north -small", h, -a, 0.0), Segment("stop", 2.0, 0.0, 0.0),
        Segment("east +small", h, 0.0, a), Segment("east -small", h, 0.0, -a), Segment("stop", 2.0, 0.0, 0.0),
        Segment("north +large", h + 1.0, b, 0.0), Segment("north -large", h + 1.0, -b, 0.0),
        Segment("stop", 3.0, 0.0, 0.0),
        Segment("east +large", h + 1.0, 0.0, b), Segment("east -large", h + 1.0, 0.0, -b),
        Segment("stop", 3.0, 0.0, 0.0),
        Segment("diagonal +", h, d, d), Segment("diagonal -", h, -d, -d), Segment("stop", 2.0, 0.0, 0.0),
        Segment("held-out north step", h + 2.0, s.heldout_step_m_s, 0.0, heldout=True),
        Segment("held-out stop", h + 2.0, 0.0, 0.0, heldout=True),
    ]


@dataclass
class Recording:
    """What the excitation produced: set-points and velocity telemetry on one clock.

    ``cmd`` rows: (t_s, vn, ve, segment index); ``vel`` rows: (t_s, vn, ve,
    segment index); ``segments``: the flown segments (a recentring move is a
    segment too, fitted like the rest).
    """

    cmd: list = field(default_factory=list)
    vel: list = field(default_factory=list)
    segments: list = field(default_factory=list)
    vehicle: str = ""
    dialect: str = ""

    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        return np.array(self.cmd, float).reshape(-1, 4), np.array(self.vel, float).reshape(-1, 4)

    def heldout_mask(self, rows: np.ndarray) -> np.ndarray:
        held = {i for i, sg in enumerate(self.segments) if sg.heldout}
        return np.isin(rows[:, 3].astype(int), list(held))


def parse_identify_section(raw: dict | None, source: str, defaults: IdentifySettings) -> IdentifySettings:
    """Validate the optional ``identify:`` section (errors name the file and key)."""
    from .config import Node

    if raw is None:
        return defaults
    node = Node(raw, source, "identify")
    kw = {}
    bounds = {
        "altitude_m": dict(gt=1.0, le=500.0), "box_half_m": dict(gt=5.0, le=1000.0),
        "small_step_m_s": dict(gt=0.0, le=5.0), "large_step_m_s": dict(gt=0.0, le=15.0),
        "hold_s": dict(gt=0.5, le=60.0), "heldout_step_m_s": dict(gt=0.0, le=15.0),
        "telemetry_rate_hz": dict(gt=1.0, le=400.0),
    }
    for key, b in bounds.items():
        if node.has(key):
            kw[key] = node.get_float(key, **b)
    node.done()
    from dataclasses import replace

    return replace(defaults, **kw)


# --------------------------------------------------------------------------- #
# The flight
# --------------------------------------------------------------------------- #


def _vd(v: Vehicle, s: IdentifySettings) -> float:
    err = v.state.relative_alt_m - s.altitude_m
    if math.isnan(err):
        return 0.0
    return min(max(s.altitude_gain_1_s * err, -2.0), 2.0)


def fly_excitation(
    v: Vehicle,
    clock: Clock,
    s: IdentifySettings,
    stop_requested: Callable[[], bool] = lambda: False,
    on_line: Callable[[str], None] = lambda _t: None,
    takeoff: bool = True,
    ready_timeout_s: float = 90.0,
    heartbeat_timeout_s: float = 10.0,
) -> Recording:
    """Take off, fly :func:`excitation` and record. Always ends with the vehicle told to stop.

    Raises
    ------
    IdentifyAborted
        A guard fired (box, lost telemetry, a stop request); the vehicle holds.
    VehicleError
        Setup failed (no heartbeat, not ready, a refused command).
    """
    rec = Recording(vehicle=v.name)
    v.wait_heartbeat(heartbeat_timeout_s)
    rec.dialect = v.dialect
    v.request_streams(s.telemetry_rate_hz)
    deadline = clock.now() + ready_timeout_s
    while v.readiness():
        v.poll()
        if stop_requested():
            raise IdentifyAborted("interrupted while waiting for readiness")
        if clock.now() > deadline:
            raise NotReady(f"{v.name} not ready after {ready_timeout_s:g} s: {v.readiness()}")
        v.send_heartbeat()
        clock.sleep(0.1)
    st = v.state
    v.origin = (st.lat_deg, st.lon_deg, st.alt_m - st.relative_alt_m)
    period = 1.0 / s.rate_hz
    airborne = v.armed and v.state.relative_alt_m > 1.0  # e.g. a second identify run: no take-off
    if takeoff:
        if v.dialect == "px4" or airborne:
            end = clock.now() + 1.2
            while clock.now() < end:
                v.poll()
                v.send_velocity_ned(0.0, 0.0, 0.0)
                clock.sleep(0.05)
            v.set_mode("OFFBOARD" if v.dialect == "px4" else "GUIDED")
            if not v.armed:
                v.arm()
        else:
            v.set_mode("GUIDED")
            v.arm()
            v.takeoff(s.altitude_m)
        on_line(f"{'already flying' if airborne else 'armed'}; climbing to {s.altitude_m:g} m")
        deadline = clock.now() + 20.0 + s.altitude_m / 0.5
        while abs(v.state.relative_alt_m - s.altitude_m) >= 0.3:
            v.poll()
            if clock.now() > deadline:
                raise NotReady(f"takeoff to {s.altitude_m:g} m did not complete ({v.state.relative_alt_m:.1f} m)")
            if stop_requested():
                _hold(v, clock)
                raise IdentifyAborted("interrupted during takeoff")
            if v.dialect == "px4" or airborne or v.state.relative_alt_m > s.altitude_m - 0.5:
                v.send_velocity_ned(0.0, 0.0, _vd(v, s))
            clock.sleep(period)
    v.poll()
    p0 = np.array(v.state.pos_ned_m[:2], float)
    on_line(f"at {v.state.relative_alt_m:.1f} m; exciting inside ±{s.box_half_m:g} m of "
            f"N {p0[0]:.1f} E {p0[1]:.1f}")
    plan = excitation(s)
    segment = {"index": None}

    boot_s: list[float] = []  # each velocity sample's time on the vehicle's clock (time_boot_ms)

    def record(m) -> None:
        # every velocity as it arrives (read between ticks by wait_reading), with the vehicle's own time of it;
        # :func:`vehicle_times` puts the samples on our clock when the flight ends
        idx = segment["index"]
        if idx is None or m.get_type() != "GLOBAL_POSITION_INT" or v.state.t_rx_s != v.state.t_rx_s:
            return
        st = v.state
        if boot_s and st.time_boot_ms * 1e-3 <= boot_s[-1]:
            return  # a repeat (or a reboot, which the lost-telemetry guard ends)
        rec.vel.append((st.t_rx_s, st.vel_ned_m_s[0], st.vel_ned_m_s[1], idx))
        boot_s.append(st.time_boot_ms * 1e-3)

    def restamp() -> None:
        t = vehicle_times(np.array([r[0] for r in rec.vel]), np.array(boot_s))
        rec.vel[:] = [(float(ti), *r[1:]) for ti, r in zip(t, rec.vel)]

    def run_segment(seg: Segment, cmd_fn: Callable[[np.ndarray], tuple[float, float]] | None = None,
                    until: Callable[[np.ndarray], bool] | None = None) -> None:
        segment["index"] = len(rec.segments)
        idx = segment["index"]
        rec.segments.append(seg)
        t_end = clock.now() + seg.duration_s
        next_tick = clock.now()
        while clock.now() < t_end:
            v.poll()
            now = clock.now()
            p = np.array(v.state.pos_ned_m[:2], float) - p0
            if stop_requested():
                _hold(v, clock)
                raise IdentifyAborted("interrupted")
            if v.seconds_since_position() > s.lost_link_timeout_s:
                _hold(v, clock)
                raise IdentifyAborted(f"no telemetry for {v.seconds_since_position():.1f} s")
            if np.abs(p).max() > s.box_half_m:
                _hold(v, clock)
                raise IdentifyAborted(f"left the box: N {p[0]:+.1f} m, E {p[1]:+.1f} m (±{s.box_half_m:g} m)")
            if until is not None and until(p):
                break
            if now >= next_tick:
                cn, ce = (seg.vn_m_s, seg.ve_m_s) if cmd_fn is None else cmd_fn(p)
                sp = math.hypot(cn, ce)
                if sp > s.speed_max_m_s:
                    cn, ce = cn * s.speed_max_m_s / sp, ce * s.speed_max_m_s / sp
                v.send_velocity_ned(cn, ce, _vd(v, s))
                rec.cmd.append((now, cn, ce, idx))
                next_tick += period
            wait_reading(clock, [v], min(next_tick, clock.now() + period))

    def recentre() -> None:
        # a slow proportional return to the centre: a closed-loop segment, fitted like the others
        def cmd(p: np.ndarray) -> tuple[float, float]:
            c = -0.5 * p
            n = float(np.hypot(*c))
            return tuple(c * (1.5 / n)) if n > 1.5 else (float(c[0]), float(c[1]))

        run_segment(Segment("recentre", 30.0, 0.0, 0.0), cmd, until=lambda p: float(np.hypot(*p)) < 1.5)
        run_segment(Segment("stop", 2.0, 0.0, 0.0))

    v.listeners.append(record)
    try:
        for seg in plan:
            if seg.name.endswith("+large") or seg.name.startswith("held-out north"):
                v.poll()
                p = np.array(v.state.pos_ned_m[:2], float) - p0
                if float(np.abs(p).max()) > 0.5 * s.box_half_m:
                    on_line(f"recentring from N {p[0]:+.1f} E {p[1]:+.1f} m")
                    recentre()
            on_line(f"{seg.name}: N {seg.vn_m_s:+.2f} E {seg.ve_m_s:+.2f} m/s for {seg.duration_s:g} s")
            run_segment(seg)
    except IdentifyAborted as exc:
        exc.recording = rec  # what was flown is kept
        raise
    finally:
        v.listeners.remove(record)
        restamp()
    v.send_velocity_ned(0.0, 0.0, 0.0)
    return rec


def vehicle_times(rx_s: np.ndarray, boot_s: np.ndarray, window_s: float = 2.0) -> np.ndarray:
    """Telemetry samples' times on our clock, from the vehicle's own (``time_boot_ms``).

    A sample's receive time is its true time plus the latency of both processes and the link: a
    millisecond or two, but on a loaded machine a stall of either end delays some samples by tens of
    milliseconds (up to 0.45 s of simulated time seen with sitl-mock at 4x beside a compile), which a fit
    takes for pure delay and trades against the lag. The vehicle stamps each sample when it was true;
    the offset between its clock and ours is the *least* latency seen, taken per ``window_s`` window and
    interpolated between windows, so a clock that drifts against ours (PX4 SIH: about 0.5 s a minute)
    is followed and the samples keep our clock's scale, on which the set-points are timed.
    """
    rx_s, boot_s = np.asarray(rx_s, float), np.asarray(boot_s, float)
    if rx_s.size < 2:
        return rx_s.copy()
    off = rx_s - boot_s
    k = np.floor((boot_s - boot_s[0]) / window_s).astype(int)
    at = np.array([np.flatnonzero(k == j)[np.argmin(off[k == j])] for j in np.unique(k)])  # least latency
    tb, lows = boot_s[at], off[at]
    if at.size == 1:
        return boot_s + lows[0]
    mid = np.interp(boot_s, tb, lows)
    # before the first and after the last window's least-latency sample: that first / last segment's drift
    head, tail = boot_s < tb[0], boot_s > tb[-1]
    mid[head] = lows[0] + (boot_s[head] - tb[0]) * (lows[1] - lows[0]) / (tb[1] - tb[0])
    mid[tail] = lows[-1] + (boot_s[tail] - tb[-1]) * (lows[-1] - lows[-2]) / (tb[-1] - tb[-2])
    return boot_s + mid


def _hold(v: Vehicle, clock: Clock) -> None:
    """Stop: zero velocity, then the autopilot's hold mode (best effort, bounded)."""
    try:
        v.send_velocity_ned(0.0, 0.0, 0.0)
        v.request_mode(v.hold_mode())
        end = clock.now() + 3.0
        while clock.now() < end and v.mode != v.hold_mode():
            v.poll()
            v.keep_setpoint_alive()
            clock.sleep(0.05)
    except (VehicleError, OSError):
        pass


# --------------------------------------------------------------------------- #
# The fit
# --------------------------------------------------------------------------- #


@dataclass(frozen=True)
class IdentifyResult:
    """A fitted recording.

    ``heldout_rms_fraction``: RMS of predicted minus measured velocity over the
    held-out step and stop, as a fraction of the step's size (nan if none).
    """

    fit: vm.FitResult
    heldout_rms_fraction: float
    heldout_step_m_s: float
    duration_s: float
    fitted_duration_s: float
    t_grid_s: np.ndarray
    cmd_grid: np.ndarray
    v_fit_grid: np.ndarray

    def to_dict(self) -> dict:
        f = self.fit
        m = f.model
        t50, t90 = m.step_times_s()
        return {
            "structure": f.structure,
            "model": {k: (None if isinstance(x, float) and math.isinf(x) else x) for k, x in m.to_dict().items()},
            "params": f.params,
            "ci95": f.ci95,
            "rms_residual_m_s": f.rms_residual_m_s,
            "n_samples": f.n_samples,
            "effective_samples": f.effective_samples,
            "bic": {k: v[0] for k, v in f.candidates.items()},
            "rms_by_structure_m_s": {k: v[1] for k, v in f.candidates.items()},
            "heldout_rms_fraction": self.heldout_rms_fraction,
            "heldout_step_m_s": self.heldout_step_m_s,
            "flight_s": self.duration_s,
            "fitted_s": self.fitted_duration_s,
            "small_step_t50_s": t50,
            "small_step_t90_s": t90,
        }


def fit_recording(rec: Recording, structures: Sequence[str] = tuple(vm.STRUCTURES), dt_s: float = 0.01
                  ) -> IdentifyResult:
    """Fit every structure to the recording minus the held-out segments; keep the lowest BIC."""
    cmd, vel = rec.arrays()
    if cmd.shape[0] < 20 or vel.shape[0] < 20:
        raise ValueError(f"recording too short: {cmd.shape[0]} set-points, {vel.shape[0]} velocity samples")
    held = rec.heldout_mask(vel)
    noise = vm.telemetry_noise_m_s(vel[:, 1:3])
    fit = vm.select_model(cmd[:, 0], cmd[:, 1:3], vel[:, 0], vel[:, 1:3], mask=~held, structures=tuple(structures),
                          noise_m_s=noise, dt_s=dt_s)
    tg, cg = vm._grid(cmd[:, 0], cmd[:, 1:3], dt_s)
    v0 = vel[np.argmin(np.abs(vel[:, 0] - tg[0])), 1:3]
    vg = vm.simulate_velocity(fit.model, tg, cg, v0)
    frac, step = math.nan, math.nan
    if held.any():
        pred = np.stack([np.interp(vel[held, 0], tg, vg[:, j]) for j in (0, 1)], axis=1)
        hs = [sg for sg in rec.segments if sg.heldout and (sg.vn_m_s or sg.ve_m_s)]
        step = math.hypot(hs[0].vn_m_s, hs[0].ve_m_s) if hs else 1.0
        frac = vm.normalized_rms_error(vel[held, 1:3], pred, step)
    t_fit = vel[~held, 0]
    return IdentifyResult(fit, frac, step, float(cmd[-1, 0] - cmd[0, 0]),
                          float(t_fit.max() - t_fit.min()) if t_fit.size else 0.0, tg, cg, vg)


def write_recording(rec: Recording, path: Path) -> None:
    """``recording.csv``: kind (cmd|vel), t_s, vn_m_s, ve_m_s, segment, heldout, segment name."""
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["kind", "t_s", "vn_m_s", "ve_m_s", "segment", "heldout", "name"])
        for kind, rows in (("cmd", rec.cmd), ("vel", rec.vel)):
            for t, a, b, i in rows:
                sg = rec.segments[int(i)]
                w.writerow([kind, f"{t:.4f}", f"{a:.4f}", f"{b:.4f}", int(i), int(sg.heldout), sg.name])


def read_recording(path: str | Path) -> Recording:
    """Read a ``recording.csv`` back (raises ValueError with the line on bad rows)."""
    rec = Recording()
    segs: dict[int, Segment] = {}
    with open(path, newline="") as fh:
        r = csv.reader(fh)
        head = next(r, None)
        if head is None or head[:4] != ["kind", "t_s", "vn_m_s", "ve_m_s"]:
            raise ValueError(f"{path}: not an identify recording (header {head!r})")
        for ln, row in enumerate(r, start=2):
            try:
                kind, t, a, b, i, held, name = row
                t, a, b, i = float(t), float(a), float(b), int(i)
            except ValueError:
                raise ValueError(f"{path}:{ln}: bad row {row!r}") from None
            if kind not in ("cmd", "vel"):
                raise ValueError(f"{path}:{ln}: kind must be cmd or vel, got {kind!r}")
            segs.setdefault(i, Segment(name, 0.0, 0.0, 0.0, held == "1"))
            (rec.cmd if kind == "cmd" else rec.vel).append((t, a, b, i))
    # segment set-points from their first command (for the held-out step's size)
    first: dict[int, tuple[float, float]] = {}
    for t, a, b, i in rec.cmd:
        first.setdefault(i, (a, b))
    n = max(segs) + 1 if segs else 0
    rec.segments = [Segment(segs[i].name, 0.0, *first.get(i, (0.0, 0.0)), segs[i].heldout) if i in segs
                    else Segment("?", 0.0, 0.0, 0.0) for i in range(n)]
    rec.cmd.sort()
    rec.vel.sort()
    return rec


def fragment_yaml(res: IdentifyResult, source: str, extends: str | None = None) -> str:
    """The ``vehicle_model:`` section for a scenario, with the fit recorded beside it.

    With ``extends`` (the scenario flown) the fragment is itself a scenario: that one with
    the identified response, ready for ``mavswarm analyze`` / ``plan`` / ``tune``.
    """
    f = res.fit
    m = f.model.to_dict()
    lines = [
        f"# mavswarm identify: {source}",
        f"# structure {f.structure} (lowest BIC of {', '.join(f.candidates)}); RMS residual "
        f"{f.rms_residual_m_s:.4f} m/s; held-out step predicted within {res.heldout_rms_fraction * 100:.1f} % RMS",
    ]
    if extends is not None:
        lines += [f"extends: {json.dumps(extends)}", "# the scenario flown, with the identified response:"]
    else:
        lines.append("# paste into a scenario (or put `extends: SCENARIO.yaml` on top of this file)")
    lines.append("vehicle_model:")
    for k, v in m.items():
        ci = f.ci95.get(k)
        val = "null" if v is None else ("0" if abs(v) < 1e-9 else f"{v:.4g}")
        lines.append(f"  {k}: {val}" + (f"    # ± {ci:.2g} (95 %)" if ci is not None else ""))
    lines += [
        f"  source: {json.dumps(source)}",
        "# the bridge's set-point rule assumes a first-order lag of velocity_time_constant_s;",
        f"# matching it to the identified lag: bridge: {{velocity_time_constant_s: {f.model.lag_s:.3g}}}",
    ]
    return "\n".join(lines) + "\n"


def write_outputs(rec: Recording | None, res: IdentifyResult, out: Path, source: str, figures: bool = True,
                  extends: str | None = None, write_recording_csv: bool = True) -> list:
    """recording.csv (when flown), vehicle_model.yaml, fit.json, identify.png; returns the paths written."""
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    if rec is not None and write_recording_csv:
        write_recording(rec, out / "recording.csv")
        paths.append(out / "recording.csv")
    (out / "vehicle_model.yaml").write_text(fragment_yaml(res, source, extends))
    (out / "fit.json").write_text(json.dumps(res.to_dict(), indent=2))
    paths += [out / "vehicle_model.yaml", out / "fit.json"]
    if figures:
        p = plot_fit(rec, res, out / "identify.png", source)
        if p is not None:
            paths.append(p)
    return paths


def plot_fit(rec: Recording | None, res: IdentifyResult, path: Path, title: str) -> Path | None:
    """Measured vs fitted velocity on both axes, the held-out part shaded."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:  # pragma: no cover - plot extra not installed
        return None
    fig, axes = plt.subplots(2, 1, figsize=(10, 6), sharex=True)
    t0 = res.t_grid_s[0]
    vel = np.array(rec.vel, float) if rec is not None else None
    for j, (ax, name) in enumerate(zip(axes, ("north", "east"))):
        ax.plot(res.t_grid_s - t0, res.cmd_grid[:, j], color="0.6", lw=0.8, label="set-point")
        if vel is not None:
            ax.plot(vel[:, 0] - t0, vel[:, 1 + j], ".", ms=2, color="C0", label="measured")
            held = rec.heldout_mask(vel)
            if held.any():
                ax.axvspan(vel[held, 0].min() - t0, vel[held, 0].max() - t0, color="C3", alpha=0.08,
                           label="held out (not fitted)")
        ax.plot(res.t_grid_s - t0, res.v_fit_grid[:, j], color="C1", lw=1.2, label=f"fitted ({res.fit.structure})")
        ax.set_ylabel(f"v {name} (m/s)")
        ax.grid(alpha=0.3)
    axes[0].legend(loc="upper right", fontsize=8, ncol=2)
    axes[1].set_xlabel("t (s)")
    m = res.fit.model
    fig.suptitle(f"{title}: lag {m.lag_s:.3f} s, delay {m.delay_s * 1e3:.0f} ms, gain {m.gain:.3f}"
                 + ("" if math.isinf(m.accel_max_m_s2) else f", a_max {m.accel_max_m_s2:.2f} m/s²")
                 + (f", slow {m.slow_fraction:.2f}@{m.slow_lag_s:.1f} s" if m.has_slow_part else "")
                 + f"; held-out {res.heldout_rms_fraction * 100:.1f} % RMS", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def format_result(res: IdentifyResult) -> str:
    """The human-readable fit: parameters with 95 % intervals, residual, model order, held-out error."""
    f = res.fit
    names = {"gain": ("steady-state gain", ""), "lag_s": ("lag", "s"), "delay_s": ("pure delay", "s"),
             "accel_max_m_s2": ("acceleration limit", "m/s^2"), "slow_fraction": ("slow part", ""),
             "slow_lag_s": ("slow lag", "s")}
    lines = [f"Fitted {f.structure} to {res.fitted_duration_s:.0f} s of {res.duration_s:.0f} s flown "
             f"({f.n_samples} residuals, ~{f.effective_samples:.0f} independent)"]
    for k, v in f.params.items():
        label, unit = names[k]
        lines.append(f"  {label:<20} {v:9.4f} ± {f.ci95[k]:.4f} {unit}  (95 %)")
    lines.append(f"  {'telemetry noise':<20} {f.model.noise_m_s:9.4f} m/s (per axis)")
    lines.append(f"  RMS residual {f.rms_residual_m_s:.4f} m/s")
    lines.append("  model order by BIC (lower is better): " + ", ".join(
        f"{k} {b:.0f} (rms {r:.3f})" for k, (b, r) in sorted(f.candidates.items(), key=lambda kv: kv[1][0])))
    if not math.isnan(res.heldout_rms_fraction):
        lines.append(f"  held-out {res.heldout_step_m_s:g} m/s step: predicted within "
                     f"{res.heldout_rms_fraction * 100:.1f} % RMS of the step")
    t50, t90 = f.model.step_times_s()
    lines.append(f"  small-step response: 50 % at {t50:.2f} s, 90 % at {t90:.2f} s")
    return "\n".join(lines)



# --------------------------------------------------------------------------- #
# The command
# --------------------------------------------------------------------------- #


def run_command(target: str | None, *, vehicle: str = "leader", recording: str | None = None,
                out: str | None = None, figures: bool = True, as_json: bool = False, speedup: float = 1.0,
                overrides: dict | None = None, dialect: str = "auto", system_id: int | None = None,
                print_fn: Callable[[str], None] = print) -> int:
    """``mavswarm identify``: returns the exit status (0 fitted, 1 aborted by a guard, 128+N on signal N).

    Bad input raises :class:`~mavswarm.config.ConfigError` or ``ValueError`` (the CLI turns them into exit 2).
    """
    import dataclasses
    import signal
    import sys
    import time

    from .clock import WallClock
    from .config import ConfigError, load_scenario
    from .vehicle import EndpointError, TlogWriter, exposed_address, open_transport

    # ``print_fn`` gets the document; progress goes there too, except with ``as_json``, where stdout carries
    # the document alone and progress goes to stderr
    say = (lambda m: print(m, file=sys.stderr, flush=True)) if as_json else print_fn
    settings = IdentifySettings()
    conn = None
    extends = None
    if recording is not None:
        try:
            rec = read_recording(recording)
        except OSError as exc:
            raise ValueError(f"cannot read {recording}: {exc.strerror or exc}") from None
        res = fit_recording(rec)
        return _report(rec, res, out, figures, as_json, str(recording), print_fn, say, None, flown=False)
    if target is None:
        raise ValueError("give a scenario YAML, a connection string or --recording CSV")
    looks_like_file = target.endswith((".yaml", ".yml")) or Path(target).is_file()
    if looks_like_file:
        sc = load_scenario(target)
        b = sc.bridge
        settings = dataclasses.replace(
            settings, altitude_m=sc.formation.altitude_m, rate_hz=b.rate_hz,
            lost_link_timeout_s=b.lost_link_timeout_s, altitude_gain_1_s=b.altitude_gain_1_s,
            speed_max_m_s=b.speed_max_m_s, box_half_m=min(settings.box_half_m, b.geofence_radius_m),
            telemetry_rate_hz=b.telemetry_rate_hz or max(2.0 * b.rate_hz, 10.0))
        settings = parse_identify_section(sc.raw_sections.get("identify"), sc.source, settings)
        extends = str(Path(target).resolve())
        if sc.vehicles is None:
            raise ConfigError(target, "vehicles", "required to identify: the endpoint to fly")
        names = ["leader"] + [f"follower{f.id}" for f in sc.formation.followers]
        by_name = dict(zip(names, [sc.vehicles.leader, *sc.vehicles.followers]))
        if vehicle not in by_name:
            raise ValueError(f"--vehicle must be one of {', '.join(by_name)}, got {vehicle!r}")
        ep = by_name[vehicle]
        conn, system_id, dialect = ep.connection, ep.system_id, sc.vehicles.dialect
        ready_timeout, hb_timeout = sc.vehicles.ready_timeout_s, sc.vehicles.heartbeat_timeout_s
    else:
        conn, ready_timeout, hb_timeout = target, 120.0, 15.0
    if overrides:
        settings = dataclasses.replace(settings, **{k: v for k, v in overrides.items() if v is not None})
    if not speedup > 0:
        raise ValueError(f"--speedup must be > 0, got {speedup:g}")
    host = exposed_address(conn)
    if host is not None:
        say(f"mavswarm identify: listens on {host} ({conn}): reachable from other machines")
    try:
        transport = open_transport(conn)
    except EndpointError as exc:
        raise ValueError(str(exc)) from None
    out_dir = Path(out) if out else Path("runs") / time.strftime("identify-%Y%m%d-%H%M%S")
    out_dir.mkdir(parents=True, exist_ok=True)
    clock = WallClock(speedup)
    tlog = TlogWriter(str(out_dir / "flight.tlog"), epoch_s=time.time() - clock.now())
    stop = {"signal": 0}

    def on_signal(signum, _frame):
        stop["signal"] = signum

    old = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    v = Vehicle(vehicle, transport, clock, system_id, dialect, tlog)
    rec = None
    try:
        say(f"mavswarm identify: {conn}; logs in {out_dir}")
        try:
            rec = fly_excitation(v, clock, settings, lambda: stop["signal"] != 0, say,
                                 ready_timeout_s=ready_timeout, heartbeat_timeout_s=hb_timeout)
        except (IdentifyAborted, VehicleError) as exc:
            print(f"mavswarm identify: aborted: {exc}", file=sys.stderr)
            _hold(v, clock)
            partial = getattr(exc, "recording", None)
            if partial is not None and partial.segments:
                write_recording(partial, out_dir / "recording.csv")
            return 128 + stop["signal"] if stop["signal"] else 1
        _hold(v, clock)
    finally:
        tlog.close()
        v.close()
        for sig, h in old.items():
            signal.signal(sig, h)
    res = fit_recording(rec)
    return _report(rec, res, str(out_dir), figures, as_json, f"{conn} ({rec.dialect})", print_fn, say, extends)


def _report(rec, res, out, figures, as_json, source, print_fn, say, extends, flown: bool = True) -> int:
    import time

    out_dir = Path(out) if out else Path("runs") / time.strftime("identify-%Y%m%d-%H%M%S")
    paths = write_outputs(rec, res, out_dir, source, figures, extends, write_recording_csv=flown)
    if as_json:
        print_fn(json.dumps(res.to_dict(), indent=2))
    else:
        print_fn(format_result(res))
    say("wrote " + ", ".join(str(p) for p in paths))
    return 0
