"""``sitl-mock`` command line: N mock vehicles over UDP (and optional TCP).

Exit status: 0 on clean shutdown (Ctrl-C / SIGTERM), 2 on a bad option, a
bad config or a busy port (one line on stderr, never a traceback).
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
from typing import Sequence

__all__ = ["main", "build_parser"]

ENV_SIGNING_KEY = "SITL_MOCK_SIGNING_KEY"


class _UsageError(Exception):
    pass


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, exit 2, no usage dump
        raise _UsageError(message)


def _home(text: str) -> tuple[float, float, float]:
    parts = text.split(",")
    try:
        if len(parts) not in (2, 3, 4):
            raise ValueError
        vals = [float(p) for p in parts[:3]]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected LAT,LON[,ALT], got {text!r}") from None
    if len(vals) == 2:
        vals.append(584.0)
    lat, lon, alt = vals
    if not (-90 <= lat <= 90 and -180 <= lon <= 180):
        raise argparse.ArgumentTypeError(f"latitude/longitude out of range in {text!r}")
    return lat, lon, alt


def _is_loopback(host: str) -> bool:
    import ipaddress

    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return host == "localhost"


def _hostport(text: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep or not host:
        raise argparse.ArgumentTypeError(f"expected HOST:PORT, got {text!r}")
    try:
        p = int(port)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected HOST:PORT, got {text!r}") from None
    if not 1 <= p <= 65535:
        raise argparse.ArgumentTypeError(f"port out of range in {text!r}")
    return host, p


def _port(text: str) -> int:
    try:
        p = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a port number, got {text!r}") from None
    if not 0 <= p <= 65535:
        raise argparse.ArgumentTypeError(f"port out of range: {p}")
    return p


def _positive(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not v > 0 or v != v or v == float("inf"):
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return v


def _count(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if not 1 <= v <= 250:
        raise argparse.ArgumentTypeError(f"expected 1..250, got {v}")
    return v


def build_parser() -> argparse.ArgumentParser:
    """Return the argument parser of ``sitl-mock``."""
    p = _Parser(prog="sitl-mock", description="Kinematic MAVLink autopilot(s) that real clients accept as "
                "ArduPilot or PX4.")
    p.add_argument("--count", type=_count, default=1, help="number of vehicles (default 1)")
    p.add_argument("--personality", choices=("ardupilot", "px4"), default="ardupilot")
    p.add_argument("--base-port", type=_port, default=5760,
                   help="UDP port of vehicle 0; vehicle i uses base + 10*i (default 5760)")
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1)")
    p.add_argument("--tcp", action="store_true", help="also listen on TCP 5760 + 10*i (or --tcp-base-port)")
    p.add_argument("--tcp-base-port", type=_port, default=5760)
    p.add_argument("--out", type=_hostport, action="append", default=[],
                   help="push to HOST:PORT (+i for vehicle i), like PX4 SITL to 14540+i; repeatable")
    p.add_argument("--speedup", type=_positive, default=1.0, help="simulated seconds per wall second")
    p.add_argument("--home", type=_home, default=None, help="LAT,LON[,ALT] of vehicle 0")
    p.add_argument("--config", default=None, help="YAML/JSON/TOML file of MockConfig settings")
    p.add_argument("--seed", type=int, default=0, help="noise seed")
    p.add_argument("--ideal", action="store_true",
                   help="the ideal vehicle: no calibrated response or noise (fields a --config sets still win)")
    p.add_argument("--signing-key-file", default=None,
                   help=f"file holding the MAVLink 2 signing secret (64 hex digits or a passphrase); "
                        f"or set {ENV_SIGNING_KEY}")
    p.add_argument("--quiet", action="store_true", help="print only the ready lines")
    p.add_argument("--exit-with-parent", action="store_true",
                   help="stop (as on SIGTERM) when the process that started this one exits, so that a test "
                        "runner or a script killed without its clean-up leaves no vehicle behind")
    return p


def _say(line: str) -> None:
    """Print a status line; a reader that went away (its parent killed, a closed pipe) costs the line, not the
    shutdown: stdout then goes to /dev/null, as Python's docs advise for SIGPIPE."""
    try:
        print(line, flush=True)
    except BrokenPipeError:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)


def _load_signing_key(args: argparse.Namespace) -> bytes | None:
    from .fleet import signing_key_from_text
    text = None
    if args.signing_key_file:
        try:
            with open(args.signing_key_file, encoding="utf-8") as fh:
                text = fh.read()
        except OSError as e:
            raise _UsageError(f"--signing-key-file: cannot read {args.signing_key_file}: {e.strerror}") from None
        if not text.strip():
            raise _UsageError(f"--signing-key-file: {args.signing_key_file} is empty")
    elif os.environ.get(ENV_SIGNING_KEY):
        text = os.environ[ENV_SIGNING_KEY]
    return signing_key_from_text(text) if text is not None else None


def main(argv: Sequence[str] | None = None) -> int:
    """Run ``sitl-mock``; return the exit status."""
    from .clock import WallClock
    from .config import ConfigError, MockConfig, load_config
    from .fleet import DEFAULT_HOME, Fleet
    from .server import PortInUseError, UdpFleetServer

    parser = build_parser()
    try:
        args = parser.parse_args(argv)
        config = load_config(args.config) if args.config else MockConfig()
        if args.ideal:
            config = config.replace(ideal=True)
        key = _load_signing_key(args)
        fleet = Fleet(count=args.count, personality=args.personality, clock=WallClock(speedup=args.speedup),
                      home=args.home or DEFAULT_HOME, config=config, seed=args.seed, signing_key=key)
        last_udp = args.base_port + 10 * (args.count - 1)
        last_tcp = args.tcp_base_port + 10 * (args.count - 1)
        if last_udp > 65535 or (args.tcp and last_tcp > 65535):
            raise _UsageError(f"--base-port: {args.count} vehicles need ports up to {max(last_udp, last_tcp)} (> 65535)")
        server = UdpFleetServer(fleet, base_port=args.base_port, host=args.host,
                                tcp_base_port=args.tcp_base_port if args.tcp else None, outs=args.out)
        server.open()
        if not _is_loopback(args.host):
            print(f"sitl-mock: listening on {args.host}: reachable from other machines, not only 127.0.0.1",
                  file=sys.stderr, flush=True)
    except _UsageError as e:
        print(f"sitl-mock: error: {e}", file=sys.stderr)
        return 2
    except ConfigError as e:
        print(f"sitl-mock: config error: {e}", file=sys.stderr)
        return 2
    except PortInUseError as e:
        print(f"sitl-mock: error: {e.strerror}", file=sys.stderr)
        return 2
    except (OSError, ValueError) as e:
        msg = getattr(e, "strerror", None) or str(e)
        print(f"sitl-mock: error: {msg}", file=sys.stderr)
        return 2

    def _on_signal(signum: int, frame: object) -> None:
        server.request_stop()

    signal.signal(signal.SIGTERM, _on_signal)
    signal.signal(signal.SIGINT, _on_signal)
    if args.exit_with_parent:
        server.stop_when_parent_exits()
    for i in range(args.count):
        conns = server.connection_strings(i)
        _say(f"sitl-mock: vehicle {i} sysid {i + 1} {args.personality} ready: {' '.join(conns)}")
    if not args.quiet and key is not None:
        _say("sitl-mock: MAVLink 2 signing enabled")
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        server.close()
    if server.parent_exited:
        try:
            print(f"sitl-mock: parent process {server.parent_exited} exited; stopped", file=sys.stderr, flush=True)
        except OSError:
            pass
    if not args.quiet:
        _say("sitl-mock: stopped")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
