"""``mavswarm`` command line: a thin argparse layer over the library.

Exit status (the table per command is in docs/user-guide.md, "Exit status"):
0 success, 1 the job ran and failed (a formation that did not converge or was
aborted by a guard, a NO-GO plan), 2 bad input (arguments, configuration, an
endpoint that cannot be opened), 128 + N stopped by signal N (130 Ctrl-C,
143 SIGTERM) where the command flies vehicles; ``shim`` ends on a signal as
its normal way to stop (0).
"""

from __future__ import annotations

import argparse
import json
import math
import signal
import sys
from typing import Any, Callable, Sequence

from . import __version__
from .config import ConfigError, load_scenario

__all__ = ["main", "build_parser"]

EXIT_OK, EXIT_FAILED, EXIT_USAGE, EXIT_INTERRUPTED = 0, 1, 2, 130


class UsageError(Exception):
    """Bad command-line input detected after parsing."""


def _fmt_s(x: float) -> str:
    if math.isinf(x):
        return "inf"
    if math.isnan(x):
        return "n/a"
    return f"{x * 1e3:.2f} ms"


def _fmt_m(x: float) -> str:
    return "inf" if math.isinf(x) else f"{x:.2f} m"


def format_analysis(report) -> str:
    """Human-readable table of an :class:`~mavswarm.analysis.AnalysisReport`."""
    s = report.stability
    req = report.requirement_s
    lines = [
        f"Scenario: {report.scenario}    delay requirement: {_fmt_s(req)}",
        "",
        "Stability (delay between the followers)",
        f"  Corollary 1, as printed (eq. 9 M1)   x {_fmt_s(s.corollary1_x_s):>10}   y {_fmt_s(s.corollary1_y_s):>10}"
        f"   min {_fmt_s(s.corollary1_s):>10}",
    ]
    if not math.isnan(s.corollary1_printed_s):
        lines.append(
            f"  Corollary 1, printed M1 (typo)       x {_fmt_s(s.corollary1_printed_x_s):>10}"
            f"   y {_fmt_s(s.corollary1_printed_y_s):>10}   min {_fmt_s(s.corollary1_printed_s):>10}"
        )
    if s.delay_independent:
        margin = f"stable for every constant delay (min |z| = {s.min_z_modulus:.4f} > 1)"
    else:
        margin = f"{_fmt_s(s.constant_delay_margin_s)} (crossing at {s.crossing_omega_rad_s:.4g} rad/s)"
    lines += [
        f"  Exact constant-delay margin          {margin}",
        f"  Certified bound, any time-varying delay in [0, h]: h < {_fmt_s(s.time_varying_bound_s)}",
        f"  Rightmost root at {_fmt_s(req)}: {s.rightmost_root_at_requirement.real:.4f}"
        f" {s.rightmost_root_at_requirement.imag:+.4f}j",
    ]
    verdicts = [
        ("Corollary 1", req <= s.corollary1_s),
        ("time-varying bound", req < s.time_varying_bound_s),
        ("constant-delay margin", req < s.constant_delay_margin_s),
    ]
    lines.append("  Requirement met by: " + ", ".join(f"{n} {'yes' if ok else 'NO'}" for n, ok in verdicts))
    lines += ["", f"Reliability P[tau <= {_fmt_s(req)}] of the follower link"]
    has_mc = any(r.monte_carlo is not None for r in report.reliability)
    head = f"  {'density /m^2':>12}  {'spacing':>9}  {'Lemma 1':>8}  {'exact':>8}"
    if has_mc:
        head += f"  {'Monte Carlo':>18}"
    lines.append(head)
    for r in report.reliability:
        row = f"  {r.density_per_m2:>12.3g}  {_fmt_m(r.spacing_m):>9}  {r.approx:>8.4f}  {r.exact:>8.4f}"
        if r.monte_carlo is not None:
            row += f"  {r.monte_carlo:>9.4f} ± {r.monte_carlo_stderr:.4f}"
        lines.append(row)
    lines += ["", f"Largest follower spacing for reliability >= {report.target:g}"]
    lines.append(f"  {'density /m^2':>12}  {'Lemma 1':>9}  {'exact':>9}")
    for lam, a, e in zip(report.densities_per_m2, report.max_spacing_approx_m, report.max_spacing_exact_m):
        lines.append(f"  {lam:>12.3g}  {_fmt_m(a):>9}  {_fmt_m(e):>9}")
    lines.append(f"  (configured follower spacing: {_fmt_m(report.follower_spacing_m)})")
    if getattr(report, "links", ()):
        from .analysis import format_links

        lines += format_links(report)
    if getattr(report, "vehicle", None) is not None:
        from .analysis import format_with_vehicle

        lines += format_with_vehicle(report.vehicle, req)
    return "\n".join(lines)


def _cmd_analyze(args: argparse.Namespace) -> int:
    from .analysis import analyze_scenario

    if args.reliability_target is not None and not 0.0 < args.reliability_target < 1.0:
        raise UsageError(f"--reliability-target must be in (0, 1), got {args.reliability_target:g}")
    if args.monte_carlo < 0:
        raise UsageError(f"--monte-carlo must be >= 0, got {args.monte_carlo}")
    scenario = load_scenario(args.config)
    report = analyze_scenario(scenario, args.reliability_target, args.monte_carlo, args.seed)
    if args.json:
        print(json.dumps(report.to_dict(), indent=2))
    else:
        print(format_analysis(report))
    return EXIT_OK


def _cmd_fly(args: argparse.Namespace) -> int:
    import dataclasses
    import time
    from pathlib import Path

    from .bridge import Bridge, link_lines, make_links
    from .clock import WallClock
    from .vehicle import EndpointError, TlogWriter, Vehicle, exposed_address, load_signing_key, open_transport
    from .watching import WatchError, close_taps, final_report, open_taps

    if args.duration is not None and not args.duration > 0:
        raise UsageError(f"--duration must be > 0, got {args.duration:g}")
    if args.rate is not None and not 0 < args.rate <= 400:
        raise UsageError(f"--rate must be in (0, 400] Hz, got {args.rate:g}")
    if not args.speedup > 0:
        raise UsageError(f"--speedup must be > 0, got {args.speedup:g}")
    if args.sitl is not None:  # the swarm's endpoints replace the config's: it may name fewer than it flies
        from .sitl_instances import swarm_scenario

        sc = swarm_scenario(args.config)
    else:
        sc = load_scenario(args.config)
    if sc.vehicles is None:
        raise ConfigError(args.config, "vehicles", "required to fly: leader and follower endpoints")
    if args.rate is not None:
        sc = dataclasses.replace(sc, bridge=dataclasses.replace(sc.bridge, rate_hz=args.rate))
    log_dir = Path(args.log_dir) / time.strftime("fly-%Y%m%d-%H%M%S")
    sitl_plan = swarm = None
    if args.sitl is not None:  # --sitl BINARY: start the swarm first, stop it at the end (mavswarm.sitl_launcher)
        from .sitl_launcher import SitlError, SitlFailed, plan_for_fly, start_swarm, with_instances

        try:
            sitl_plan = plan_for_fly(sc, args.sitl, args.speedup, log_dir / "sitl")
        except SitlError as exc:
            raise UsageError(str(exc)) from None
    log_dir.mkdir(parents=True, exist_ok=True)
    clock = WallClock(args.speedup)
    tlog = TlogWriter(str(log_dir / "flight.tlog"), epoch_s=time.time() - clock.now())  # Unix time in the log
    stop = {"signal": 0}

    def on_signal(signum, _frame):
        stop["signal"] = signum

    old = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    vehicles = []
    taps: list = []
    try:
        if sitl_plan is not None:
            try:
                swarm = start_swarm(sitl_plan, lambda m: print(f"mavswarm fly: {m}", file=sys.stderr, flush=True),
                                    lambda: stop["signal"] != 0)
            except SitlError as exc:
                raise UsageError(str(exc)) from None
            except SitlFailed as exc:
                print(f"mavswarm fly: {exc}", file=sys.stderr)
                return EXIT_FAILED
            if swarm is None:
                return 128 + stop["signal"]
            sc = with_instances(sc, sitl_plan)
        try:
            key = load_signing_key(None if sc.vehicles.signing_key_file is None else str(sc.vehicles.signing_key_file),
                                   sc.vehicles.signing_key_env)
        except ValueError as exc:
            raise ConfigError(args.config, "vehicles", str(exc)) from None
        if key is not None:
            print("mavswarm fly: MAVLink 2 signing on (unsigned or wrongly signed frames are rejected)", flush=True)
        eps = [sc.vehicles.leader, *sc.vehicles.followers]
        for k, ep in enumerate(eps):
            host = exposed_address(ep.connection)
            if host is not None:  # the config asked for it; say so
                print(f"mavswarm fly: {ep.role} listens on {host} ({ep.connection}): reachable from other machines,"
                      f" not only 127.0.0.1", file=sys.stderr, flush=True)
            try:
                transport = open_transport(ep.connection)
            except EndpointError as exc:  # a bad or busy endpoint in the config: bad input, not a failed flight
                where = "vehicles.leader" if k == 0 else f"vehicles.followers[{k - 1}]"
                raise ConfigError(args.config, f"{where}.connection", str(exc)) from None
            vehicles.append(Vehicle(ep.role, transport, clock, ep.system_id, sc.vehicles.dialect, tlog,
                                    signing_key=key))
        links = make_links(sc, clock)
        try:  # --gcs / --view (issue 16)
            taps = open_taps("mavswarm fly", sc, vehicles, links, args.gcs, args.view,
                             lambda m: print(m, flush=True))
        except WatchError as exc:
            raise UsageError(str(exc)) from None
        bridge = Bridge(sc, vehicles, clock, links=links, log_dir=log_dir,
                        stop_requested=lambda: stop["signal"] != 0,
                        on_second=lambda line: print(line, flush=True), taps=taps)
        print(f"mavswarm fly: logs in {log_dir}", flush=True)
        failed = bridge.try_setup()
        if failed is not None:
            print(f"mavswarm fly: {failed}", file=sys.stderr)
            return EXIT_FAILED if not stop["signal"] else 128 + stop["signal"]
        summary = bridge.run(args.duration)
        d = summary.to_dict()
        print(f"mavswarm fly: {summary.headline()}", flush=True)
        for line in link_lines(d["links"]):
            print(line, flush=True)
        final_report("mavswarm fly", log_dir, lambda m: print(m, flush=True))
        if stop["signal"]:
            return 128 + stop["signal"]
        return EXIT_OK if summary.converged and not (swarm and swarm.failure) else EXIT_FAILED
    finally:
        close_taps(taps)
        tlog.close()
        for v in vehicles:
            v.close()
        if swarm is not None:
            swarm.stop()
        for sig, h in old.items():
            signal.signal(sig, h)


def _cmd_identify(args: argparse.Namespace) -> int:
    from .identify import run_command

    over = {"altitude_m": args.altitude, "box_half_m": args.box, "large_step_m_s": args.step,
            "hold_s": args.hold}
    lows = {"altitude_m": (1.0, 500.0), "box_half_m": (5.0, 1000.0), "large_step_m_s": (0.0, 15.0),
            "hold_s": (0.5, 60.0)}  # as the identify: section
    for k, v in over.items():
        lo, hi = lows[k]
        if v is not None and not (lo < v <= hi):
            raise UsageError(f"--{k.split('_')[0]} must be in ({lo:g}, {hi:g}], got {v:g}")
    try:
        return run_command(args.target, vehicle=args.vehicle, recording=args.recording, out=args.out,
                           figures=not args.no_figures, as_json=args.json, speedup=args.speedup, overrides=over)
    except ValueError as exc:
        if isinstance(exc, ConfigError):
            raise
        raise UsageError(str(exc)) from None


def _cmd_tune(args: argparse.Namespace) -> int:
    from .tune import run_command

    try:
        if not args.evals >= 5:
            raise UsageError(f"--evals must be >= 5, got {args.evals}")
        return run_command(args.config, as_json=args.json, objective=args.objective, max_evals=args.evals)
    except ValueError as exc:
        if isinstance(exc, ConfigError):
            raise
        raise UsageError(str(exc)) from None


def _cmd_shim(args: argparse.Namespace) -> int:
    from .shim import load_shim_model
    from .shim_proxy import ProxyError, ShimProxy, format_summary, main_loop, parse_hostport, set_realtime

    try:
        listen = parse_hostport(args.listen, "--listen")
        forward = parse_hostport(args.forward, "--forward")
    except ProxyError as exc:
        raise UsageError(str(exc)) from None
    if args.distance_m is not None and not (args.distance_m > 0 and math.isfinite(args.distance_m)):
        raise UsageError(f"--distance-m must be > 0, got {args.distance_m:g}")
    if not args.stats_interval_s >= 0:
        raise UsageError(f"--stats-interval-s must be >= 0, got {args.stats_interval_s:g}")
    if args.duration_s is not None and not args.duration_s > 0:
        raise UsageError(f"--duration-s must be > 0, got {args.duration_s:g}")
    if args.model is None:
        from .config import default_scenario_path

        _, cfg = load_shim_model(default_scenario_path())
    else:
        _, cfg = load_shim_model(args.model)
    log = None
    if args.log_csv is not None:
        try:
            log = open(args.log_csv, "w", encoding="utf-8", buffering=1 << 16)
        except OSError as exc:
            raise UsageError(f"--log-csv: cannot write {args.log_csv}: {exc.strerror or exc}") from None
        log.write("link,sysid,seq,msgid,arrival_s,requested_delay_s,sent_s,distance_m\n")
    try:
        proxy = ShimProxy(listen, forward, cfg, fixed_distance_m=args.distance_m, garbage=args.garbage, log=log)
    except ProxyError as exc:
        if log is not None:
            log.close()
        raise UsageError(str(exc)) from None
    for sig in (signal.SIGTERM, signal.SIGINT):  # Ctrl-C / SIGTERM: stop serving, print the summary
        signal.signal(sig, lambda *_: proxy.stop())
    if args.realtime:
        warning = set_realtime()
        if warning:
            print(f"mavswarm shim: {warning}", file=sys.stderr)
    la = proxy.listen_addr
    from .vehicle import exposed_address

    if exposed_address(f"udpin:{la[0]}:{la[1]}") is not None:
        print(f"mavswarm shim: listening on {la[0]}: reachable from other machines, not only 127.0.0.1",
              file=sys.stderr)
    print(f"mavswarm shim: listening on {la[0]}:{la[1]}, forwarding to {forward[0]}:{forward[1]},"
          f" mode {cfg.mode}", file=sys.stderr, flush=True)
    try:
        summary = main_loop(proxy, args.stats_interval_s, sys.stderr, args.duration_s)
    finally:
        proxy.close()
        if log is not None:
            log.close()
    if args.json:
        print(json.dumps(summary, indent=2, default=str))
    else:
        print(format_summary(summary))
    sys.stdout.flush()
    return EXIT_OK


def _cmd_plan(args: argparse.Namespace) -> int:
    import dataclasses
    import time
    from pathlib import Path

    from .checkpoint import Checkpoint, CheckpointMismatch
    from .executors import ExecutorError
    from .plan import SCHEDULER_RE, PlanError, load_plan, run_plan, write_report

    if args.runs is not None and args.runs < 0:
        raise UsageError(f"--runs must be >= 0, got {args.runs}")
    if args.workers is not None and args.workers < 1:
        raise UsageError(f"--workers must be >= 1, got {args.workers}")
    if args.max_hours is not None and not args.max_hours > 0:
        raise UsageError(f"--max-hours must be > 0, got {args.max_hours:g}")
    if args.scheduler is not None and args.scheduler != "local" and not SCHEDULER_RE.match(args.scheduler):
        raise UsageError(f"--scheduler: expected tcp://HOST:PORT or 'local', got {args.scheduler!r}")
    if args.resume and args.out and Path(args.out) != Path(args.resume):
        raise UsageError("--resume DIR writes the report into DIR: leave out --out")
    sc, settings = load_plan(args.plan)
    for opt, name in ((args.runs, "monte_carlo_runs"), (args.workers, "workers"), (args.scheduler, "scheduler"),
                      (args.max_hours, "monte_carlo_max_hours")):
        if opt is not None:
            settings = dataclasses.replace(settings, **{name: opt})
    if args.replay is not None:
        return _plan_replay(args, sc, settings)
    if "sweep" in sc.raw_sections:
        from .sweep import run_sweep_cli

        try:
            return run_sweep_cli(args, sc, settings)
        except (PlanError, CheckpointMismatch, ExecutorError, ValueError) as exc:
            if isinstance(exc, ConfigError):
                raise
            raise UsageError(str(exc)) from None
    if args.resume:
        out = Path(args.resume)
        ck = Checkpoint(out)
        if not ck.exists():
            raise UsageError(f"--resume {out}: no Monte Carlo checkpoint there ({ck.path.name})")
    else:
        out = Path(args.out) if args.out else Path("runs") / time.strftime(f"plan-{sc.name}-%Y%m%d-%H%M%S")
        ck = Checkpoint(out)
        if ck.exists():  # a fresh plan into an old folder starts afresh
            ck.path.unlink()
    t0 = time.perf_counter()
    try:
        rep = run_plan(sc, settings, progress=lambda m: print(f"[{time.perf_counter() - t0:6.1f} s] {m}",
                                                              file=sys.stderr, flush=True),
                       figures=not args.no_figures, checkpoint=ck if settings.monte_carlo_runs > 0 else None,
                       compare=args.compare)
    except (PlanError, CheckpointMismatch, ExecutorError) as exc:
        raise UsageError(str(exc)) from None
    except BaseException:
        if ck.saved_runs:
            print(f"mavswarm plan: {ck.saved_runs} Monte Carlo runs saved in {out}; "
                  f"'mavswarm plan {args.plan} --resume {out}' continues", file=sys.stderr, flush=True)
        raise
    written = write_report(rep, out, figures=not args.no_figures)
    from .report import write_dry_run
    from .watching import final_report

    write_dry_run(rep, out)  # the dry run's ticks, for report.html's panels
    final_report("mavswarm plan", out, lambda m: print(m, file=sys.stderr, flush=True))
    d = rep.to_dict()
    if args.json:
        print((out / "report.json").read_text())
    else:
        print(f"{d['verdict']}: {'; '.join(rep.reasons)}")
        for name, ok, detail in rep.checks:
            print(f"  [{'pass' if ok else 'FAIL'}] {name}: {detail}")
        mc = rep.mc_stats()
        if mc["runs"]:
            def num(x: Any, fmt: str) -> str:
                return "n/a" if x is None or (isinstance(x, float) and math.isnan(x)) else format(x, fmt)
            print(f"  Monte Carlo: {mc['runs']} runs in {num(mc['wall_s'], '.1f')} s, {mc['convergence_rate']:.1%} "
                  f"converged, settling median {num(mc['settling_time_s_median'], '.2f')} s "
                  f"(95 %: {num(mc['settling_time_s_p95'], '.2f')} s), min separation "
                  f"{num(mc['min_separation_m_min'], '.2f')} m, {num(mc['fraction_within_tau_max'], '.4f')} of "
                  f"{mc['messages']} messages within tau_max")
            if mc["worst_runs"]:
                w = mc["worst_runs"][0]
                print(f"  worst run: K={w['run']} ({w['outcome']}, worst spacing error "
                      f"{num(w['worst_spacing_error_m'], '.2f')} m); replay: mavswarm plan {args.plan} --replay {w['run']}")
        print(f"  report: {out / 'report.md'}" + (f"; figures skipped: {'; '.join(written['skipped'])}"
                                                 if written["skipped"] else ""))
    return EXIT_OK if rep.go else EXIT_FAILED


def _cmd_report(args: argparse.Namespace) -> int:
    from .report import ReportError, write_report

    try:
        path = write_report(args.run_dir)
    except ReportError as exc:
        raise UsageError(str(exc)) from None
    print(f"mavswarm report: {path}")
    return EXIT_OK


def _plan_replay(args: argparse.Namespace, sc: Any, settings: Any) -> int:
    """``mavswarm plan PLAN --replay K``: fly run K of the plan's Monte Carlo again and print its summary."""
    from .montecarlo import replay_run, run_job
    from .plan import monte_carlo_spec

    spec = monte_carlo_spec(sc, settings)
    if not 0 <= args.replay < spec.runs:
        raise UsageError(f"--replay: the plan's Monte Carlo has runs 0..{spec.runs - 1}, not {args.replay}")
    r = replay_run(spec, args.replay, record=False)
    s = r.summary
    ics = run_job(spec, args.replay).scenario.simulation.initial_conditions
    out = {"run": args.replay, "seed": r.seed, "density_per_m2": r.density_per_m2, "outcome": s["outcome"],
           "converged": s["converged"], "settling_time_s": s["settling_time_s"],
           "worst_spacing_error_m": s["worst_spacing_error_m"], "min_separation_m": s["min_separation_m"],
           "initial_conditions": [{"id": c.follower_id, "spacing_error_m": list(c.spacing_error_m),
                                   "velocity_error_m_s": list(c.velocity_error_m_s)} for c in ics]}
    if args.json:
        print(json.dumps({**out, "summary": s}, indent=2, default=str))
    else:
        def num(x: Any) -> str:
            return "n/a" if x is None else f"{x:.3f}"
        print(f"run {args.replay} (seed {r.seed}, λ = {r.density_per_m2:g}): {s['outcome']}; settling "
              f"{num(s['settling_time_s'])} s, worst spacing error {num(s['worst_spacing_error_m'])} m, "
              f"min separation {num(s['min_separation_m'])} m")
        print("  initial conditions: " + "; ".join(
            f"follower {c['id']}: δ {c['spacing_error_m'][0]:+.3f}, {c['spacing_error_m'][1]:+.3f} m, "
            f"z {c['velocity_error_m_s'][0]:+.3f}, {c['velocity_error_m_s'][1]:+.3f} m/s"
            for c in out["initial_conditions"]))
    return EXIT_OK if s["converged"] else EXIT_FAILED


def _lat_lon_alt(text: str) -> tuple[float, float, float]:
    try:
        lat, lon, alt = (float(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected LAT,LON,ALT, got {text!r}") from None
    return lat, lon, alt


def _cmd_sitl(args: argparse.Namespace) -> int:
    from .sitl_launcher import SitlError, SitlOptions, run_sitl

    opts = SitlOptions(args.config, args.autopilot, args.binary, args.netns, args.speedup, args.workdir,
                       args.first_instance, args.base_port, args.home, args.spacing, args.defaults,
                       args.ready_timeout, args.duration, args.any_interface)
    try:
        return run_sitl(opts)
    except SitlError as exc:
        raise UsageError(str(exc)) from None


def _cmd_demo(args: argparse.Namespace) -> int:
    from .demo import DemoInputError, demo_formation, run_demo

    if not args.speedup > 0:
        raise UsageError(f"--speedup must be > 0, got {args.speedup:g}")
    if not args.duration > 0:
        raise UsageError(f"--duration must be > 0, got {args.duration:g}")
    count, spacing = args.count, args.spacing
    try:
        count = None if count is None else int(count)
    except ValueError:
        raise UsageError(f"--count: expected an integer, got {args.count!r}") from None
    try:
        spacing = None if spacing is None else float(spacing)
    except ValueError:
        raise UsageError(f"--spacing: expected metres, got {args.spacing!r}") from None
    try:  # checked before anything starts
        args.scenario = demo_formation(args.shape, count, spacing)
    except DemoInputError as exc:
        raise UsageError(str(exc)) from None
    return run_demo(args)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="mavswarm",
        description="Formation flight of MAVLink UAV swarms with the wireless delay taken into account.",
    )
    p.add_argument("--version", action="version", version=f"mavswarm {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True

    a = sub.add_parser(
        "analyze",
        help="stability bounds and link reliability of a scenario",
        description="Stability bounds (Corollary 1, exact constant-delay margin, certified "
        "time-varying bound) and link reliability (Lemma 1, exact, Monte Carlo) of a scenario.",
    )
    a.add_argument("config", nargs="?", default=None, help="scenario YAML (default: the embedded paper scenario)")
    a.add_argument("--json", action="store_true", help="print the report as JSON")
    a.add_argument("--reliability-target", type=float, default=None, metavar="P",
                   help="reliability target for the spacing rule (default: the scenario's)")
    a.add_argument("--monte-carlo", type=int, default=0, metavar="N",
                   help="also estimate each reliability from N simulated network draws")
    a.add_argument("--seed", type=int, default=0, help="seed of the Monte Carlo (default 0)")
    a.set_defaults(func=_cmd_analyze)

    f = sub.add_parser(
        "fly",
        help="fly the formation on MAVLink vehicles (sitl_mock, ArduPilot SITL, PX4 SITL)",
        description="Fly a scenario's formation with the paper's control law. Exit status: 0 converged, "
        "1 not converged or aborted by a guard, 2 bad input, 128+N stopped by signal N.",
    )
    f.add_argument("config", help="scenario YAML with a vehicles: section (e.g. configs/mock.yaml)")
    f.add_argument("--duration", type=float, default=None, metavar="S", help="formation time after the run-up")
    f.add_argument("--rate", type=float, default=None, metavar="HZ", help="control rate (default: the config's)")
    f.add_argument("--log-dir", default="runs", metavar="DIR", help="where logs go (default: runs/)")
    f.add_argument("--speedup", type=float, default=1.0, metavar="N",
                   help="simulated seconds per wall second (only against sitl-mock --speedup N)")
    f.add_argument("--gcs", default=None, metavar="CONNECTION",
                   help="forward every vehicle's MAVLink to and from a ground station, e.g. udpout:127.0.0.1:14550")
    f.add_argument("--view", default=None, metavar="[HOST:]PORT", help="serve a live view of the run (127.0.0.1 by default)")
    f.add_argument("--sitl", default=None, metavar="BINARY",
                   help="start real SITL instances of vehicles.dialect's autopilot from this build (arducopter or "
                   "px4), fly them, stop them; run inside a loopback-only network namespace (docs/bridge.md)")
    f.set_defaults(func=_cmd_fly)
    pl = sub.add_parser(
        "plan",
        help="field-plan dry run: stability, link reliability, dry runs, Monte Carlo, GO/NO-GO",
        description="Is this plan safe, and how much margin does it have? Exit status: 0 GO, 1 NO-GO, "
        "2 bad input, 130 / 143 stopped by Ctrl-C / SIGTERM (what was done is saved: --resume DIR continues).",
    )
    pl.add_argument("plan", help="plan YAML: a scenario with an optional plan: section")
    pl.add_argument("--out", default=None, metavar="DIR", help="report folder (default: runs/plan-NAME-TIME)")
    pl.add_argument("--runs", type=int, default=None, metavar="N", help="Monte Carlo dry runs (default: the plan's)")
    pl.add_argument("--workers", type=int, default=None, metavar="N",
                    help="processes (default: all cores; with --scheduler local: Dask workers)")
    pl.add_argument("--scheduler", default=None, metavar="ADDR",
                    help="run the Monte Carlo on a Dask cluster: tcp://HOST:8786, or 'local' for a local one "
                    "(needs the dask extra; default: a local process pool)")
    pl.add_argument("--resume", default=None, metavar="DIR",
                    help="continue the interrupted plan whose report folder is DIR (same plan file and options)")
    pl.add_argument("--max-hours", type=float, default=None, metavar="H",
                    help="refuse a Monte Carlo estimated to take longer (default: the plan's, 24)")
    pl.add_argument("--replay", type=int, default=None, metavar="K",
                    help="fly run K of the plan's Monte Carlo again (the report names its worst runs' K)")
    pl.add_argument("--compare", default=None, metavar="CAMPAIGN.json", help="set the predictions beside a "
                    "bench/sitl.py campaign's flown draws (compare.png, a table in report.md, report.json's compare)")
    pl.add_argument("--no-figures", action="store_true", help="numbers only")
    pl.add_argument("--json", action="store_true", help="print the JSON report")
    pl.set_defaults(func=_cmd_plan)

    dm = sub.add_parser(
        "demo",
        help="mock vehicles, the delay shim and the bridge over UDP on 127.0.0.1: the paper's scenario, "
        "or --count N --shape S",
        description="Starts sitl-mock (3 vehicles, or --count N), flies the embedded paper scenario (or a "
        "formation of --count vehicles in --shape, --spacing apart, the neighbour graph derived) through the "
        "delay shim over real UDP on 127.0.0.1 at a speed-up, prints a line per simulated second and a summary, "
        "writes logs and figures. Exit status 0 when the formation converged.",
    )
    dm.add_argument("--count", default=None, metavar="N",
                    help="vehicles with the leader, 3..250 (default: the paper's three; with --shape: 3)")
    dm.add_argument("--shape", default=None, metavar="SHAPE",
                    help="triangle | line | v | grid | ring (default: the paper's triangle; with --count: triangle)")
    dm.add_argument("--spacing", default=None, metavar="M",
                    help="metres between nearest slots of a --shape/--count formation (default 6)")
    dm.add_argument("--speedup", type=float, default=10.0, metavar="N", help="simulated seconds per wall second")
    dm.add_argument("--duration", type=float, default=30.0, metavar="S", help="formation seconds (default 30)")
    dm.add_argument("--personality", choices=("ardupilot", "px4"), default="ardupilot")
    dm.add_argument("--density", type=float, default=5e-2, metavar="L", help="interferers per m^2 (default 0.05)")
    dm.add_argument("--log-dir", default="runs", metavar="DIR", help="where logs and figures go (default runs/)")
    dm.add_argument("--no-figures", action="store_true", help="skip the figures")
    dm.add_argument("--gcs", default=None, metavar="CONNECTION",
                   help="forward every vehicle's MAVLink to and from a ground station, e.g. udpout:127.0.0.1:14550")
    dm.add_argument("--view", default=None, metavar="[HOST:]PORT", help="serve a live view of the run (127.0.0.1 by default)")
    dm.set_defaults(func=_cmd_demo)

    rp = sub.add_parser("report", help="write a run's report.html (fly, demo or plan folder)",
                        description="One self-contained, interactive report.html from a run's records "
                        "(ticks.csv, summary.json; a plan's report.json).")
    rp.add_argument("run_dir", metavar="RUN_DIR", help="a runs/fly-*, runs/demo-* or plan folder")
    rp.set_defaults(func=_cmd_report)

    st = sub.add_parser(
        "sitl",
        help="start the real SITL instances a scenario flies (ArduCopter / PX4 SIH), supervise and stop them",
        description="Starts one SITL instance per vehicle of the scenario's formation, waits until each sends "
        "heartbeats, prints the vehicles: section that connects to them (stdout), supervises them until "
        "Ctrl-C / SIGTERM / --duration, and stops every one. Exit status: 0 stopped, 1 an instance exited or "
        "was not up in time, 2 bad input (nothing left running).",
    )
    st.add_argument("config", help="scenario YAML (its formation says how many vehicles)")
    st.add_argument("--autopilot", required=True, choices=("ardupilot", "px4"))
    st.add_argument("--binary", default=None, metavar="PATH",
                    help="the build: arducopter or px4 (default: env MAVSWARM_ARDUCOPTER / MAVSWARM_PX4)")
    st.add_argument("--netns", default=None, metavar="NAME",
                    help="make this loopback-only network namespace and run inside it (root)")
    st.add_argument("--speedup", type=float, default=1.0, metavar="N", help="SITL speed-up (default 1)")
    st.add_argument("--workdir", default=None, metavar="DIR",
                    help="instance directories and logs (default runs/sitl-AUTOPILOT-TIME)")
    st.add_argument("--first-instance", type=int, default=None, metavar="K",
                    help="the leader's instance number (default: the lowest free block)")
    st.add_argument("--base-port", type=int, default=None, metavar="PORT",
                    help="ArduPilot: the leader's TCP port, vehicle k at PORT + 10k (default 5760 + 10K)")
    st.add_argument("--home", type=_lat_lon_alt, default=None, metavar="LAT,LON,ALT",
                    help="the leader's take-off spot (default: the autopilot's own home)")
    st.add_argument("--spacing", type=float, default=3.0, metavar="M", help="take-off grid spacing (default 3 m)")
    st.add_argument("--defaults", default=None, metavar="PATH",
                    help="ArduPilot: the defaults file (default: the tree's copter.parm); PX4: its etc directory")
    st.add_argument("--ready-timeout", type=float, default=60.0, metavar="S",
                    help="every instance must send a heartbeat within S s (default 60)")
    st.add_argument("--duration", type=float, default=None, metavar="S", help="stop after S s (default: a signal)")
    st.add_argument("--any-interface", action="store_true",
                    help="run outside a loopback-only namespace although SITL listens on every interface")
    st.set_defaults(func=_cmd_sitl)

    idf = sub.add_parser(
        "identify",
        help="fly a short excitation on one vehicle and fit its velocity response (lag, delay, accel limit, gain)",
        description="Steps and reversals on both horizontal axes at the formation altitude inside a box, then "
        "a fit of the vehicle's velocity response with confidence intervals; writes a vehicle_model: YAML "
        "fragment and a figure. Exit status: 0 fitted, 1 aborted by a guard, 2 bad input, 128+N signal N.",
    )
    idf.add_argument("target", nargs="?", default=None,
                     help="scenario YAML with a vehicles: section, or a pymavlink connection string")
    idf.add_argument("--vehicle", default="leader", metavar="NAME",
                     help="which vehicle of the scenario: leader (default) or followerN")
    idf.add_argument("--recording", default=None, metavar="CSV", help="fit a recording.csv instead of flying")
    idf.add_argument("--altitude", type=float, default=None, metavar="M", help="flight altitude")
    idf.add_argument("--box", type=float, default=None, metavar="M", help="half-size of the safety box (default 40)")
    idf.add_argument("--step", type=float, default=None, metavar="M_S", help="large step size (default 4)")
    idf.add_argument("--hold", type=float, default=None, metavar="S", help="hold of each step (default 3)")
    idf.add_argument("--out", default=None, metavar="DIR", help="output folder (default runs/identify-TIME)")
    idf.add_argument("--speedup", type=float, default=1.0, metavar="N", help="only against sitl-mock --speedup N")
    idf.add_argument("--no-figures", action="store_true", help="skip the figure")
    idf.add_argument("--json", action="store_true", help="print the fit as JSON")
    idf.set_defaults(func=_cmd_identify)

    tu = sub.add_parser(
        "tune",
        help="gains for the vehicle you have: maximise the certified delay bound or minimise settling time",
        description="For the scenario's vehicle_model:, acceleration limit and delay requirement, search the "
        "law's gains and compare them with the configured (Table I) gains side by side.",
    )
    tu.add_argument("config", help="scenario YAML with a vehicle_model: section")
    tu.add_argument("--objective", choices=("margin", "settling"), default="settling",
                    help="maximise the certified bound, or minimise the settling time (default)")
    tu.add_argument("--evals", type=int, default=150, metavar="N", help="gain sets to try at most (default 150)")
    tu.add_argument("--json", action="store_true", help="print the comparison as JSON")
    tu.set_defaults(func=_cmd_tune)

    sh = sub.add_parser(
        "shim",
        help="MAVLink UDP proxy that delays packets by the wireless model",
        description="Bidirectional MAVLink-aware UDP proxy applying the shim's delay model "
        "between a ground station or companion (--listen) and a vehicle or SITL (--forward).",
    )
    sh.add_argument("--listen", required=True, metavar="HOST:PORT", help="address clients send to, e.g. 127.0.0.1:14550")
    sh.add_argument("--forward", required=True, metavar="HOST:PORT", help="the vehicle / SITL, e.g. 127.0.0.1:14560")
    sh.add_argument("--model", default=None, metavar="CONFIG",
                    help="scenario YAML with an optional shim: section (default: the embedded paper scenario)")
    sh.add_argument("--distance-m", type=float, default=None, metavar="D",
                    help="fixed link distance (default: from GLOBAL_POSITION_INT, else shim.distance_m)")
    sh.add_argument("--garbage", choices=("forward", "drop"), default="forward",
                    help="bytes that are not MAVLink: forward with the datagram or strip (default forward)")
    sh.add_argument("--stats-interval-s", type=float, default=5.0, metavar="S",
                    help="print live statistics every S seconds on stderr (0: never; default 5)")
    sh.add_argument("--duration-s", type=float, default=None, metavar="S", help="stop after S seconds")
    sh.add_argument("--log-csv", default=None, metavar="PATH", help="write one CSV row per delivered packet")
    sh.add_argument("--realtime", action="store_true",
                    help="run under SCHED_FIFO for sub-millisecond delay fidelity on a loaded machine (Linux, root)")
    sh.add_argument("--json", action="store_true", help="print the exit summary as JSON")
    sh.set_defaults(func=_cmd_shim)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    func: Callable[[argparse.Namespace], int] = args.func
    # SIGTERM ends any command cleanly (fly, demo and shim install their own handlers on top)
    previous = signal.signal(signal.SIGTERM, _raise_terminated)
    try:
        return func(args)
    except _Terminated:
        print("mavswarm: terminated", file=sys.stderr)
        return 128 + signal.SIGTERM
    except ConfigError as exc:
        print(f"mavswarm: config error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except UsageError as exc:
        print(f"mavswarm {args.command}: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("mavswarm: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except BrokenPipeError:
        return EXIT_OK
    except OSError as exc:  # e.g. the log directory cannot be written
        print(f"mavswarm {args.command}: {exc.strerror or exc}: {getattr(exc, 'filename', '') or ''}", file=sys.stderr)
        return EXIT_USAGE
    finally:
        signal.signal(signal.SIGTERM, previous)


class _Terminated(BaseException):
    """SIGTERM, raised in the main thread so that ``finally`` blocks (worker pools, files) run."""


def _raise_terminated(_signum: int, _frame: Any) -> None:
    raise _Terminated


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
