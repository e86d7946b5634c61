"""``vl-sitl vehicles``: N simulated ArduPlane-like vehicles serving MAVLink 2 over TCP."""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import logging
import math
import signal
import sys

from protocol.shared.cliargs import positive as _positive
from sitl.faults import FaultPlan, parse_at, parse_glitch, parse_gps_loss, parse_loss
from sitl.mavlink_server import Swarm
from sitl.model import AIRFRAME_HELP, AIRFRAMES, DEFAULT_AIRFRAME
from sitl.truth import TruthRecorder

HELP = "N simulated ArduPlane-like vehicles: vehicle i on TCP 127.0.0.1:BASE+10*i, sysid i+1"


def _nonneg(text: str) -> float:
    v = float(text)
    if not (math.isfinite(v) and v >= 0):
        raise argparse.ArgumentTypeError(f"must be a number >= 0, got {text!r}")
    return v


def _count(text: str) -> int:
    v = int(text)
    if not 1 <= v <= 250:
        raise argparse.ArgumentTypeError(f"must be an integer in 1..250, got {text!r}")
    return v


def _port(text: str) -> int:
    v = int(text)
    if not 1 <= v <= 65535:
        raise argparse.ArgumentTypeError(f"must be a TCP port in 1..65535, got {text!r}")
    return v


def _home(text: str) -> tuple[float, float, float]:
    parts = [float(x) for x in text.split(",")]
    if len(parts) != 3 or not all(math.isfinite(x) for x in parts):
        raise argparse.ArgumentTypeError(f"expected LAT,LON,ALT, got {text!r}")
    lat, lon, alt = parts
    if not (-90 < lat < 90 and -180 <= lon <= 180):
        raise argparse.ArgumentTypeError(f"latitude/longitude out of range in {text!r}")
    return lat, lon, alt


def _wind(text: str) -> tuple[float, float]:
    parts = [float(x) for x in text.split(",")]
    if len(parts) != 2 or not all(math.isfinite(x) for x in parts) or parts[0] < 0:
        raise argparse.ArgumentTypeError(f"expected SPEED,DIR (m/s >= 0, deg from), got {text!r}")
    return parts[0], parts[1]


def _sysid_value(what: str, positive: bool = False):
    """Parser of ``SYSID=VALUE`` (``--clock-offset``, ``--clock-rate``)."""
    def parse(text: str) -> tuple[int, float]:
        head, sep, tail = text.partition("=")
        try:
            sysid, v = int(head), float(tail)
        except ValueError:
            sysid, v = 0, math.nan
        if not sep or not 1 <= sysid <= 250 or not math.isfinite(v) or (positive and v <= 0):
            raise argparse.ArgumentTypeError(f"expected SYSID={what}, got {text!r}")
        return sysid, v
    parse.__name__ = what.lower()
    return parse


def _param(text: str) -> tuple[str, float]:
    """``NAME=VALUE``: one of the stub's ArduPlane parameters (sitl.autopilot.PARAM_DEFAULTS)."""
    from sitl.autopilot import PARAM_ALIASES, PARAM_DEFAULTS

    name, sep, tail = text.partition("=")
    name = name.strip().upper()
    try:
        v = float(tail)
    except ValueError:
        v = math.nan
    if not sep or not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"expected NAME=VALUE, got {text!r}")
    if name not in PARAM_DEFAULTS and name not in PARAM_ALIASES:
        raise argparse.ArgumentTypeError(f"{name}: not a parameter of the stub ({', '.join(PARAM_DEFAULTS)})")
    return name, v


def _wrap(fn):
    """Turn ValueError of a parser into an argparse error naming the value."""
    def t(text: str):
        try:
            return fn(text)
        except (ValueError, TypeError) as e:
            raise argparse.ArgumentTypeError(str(e)) from None
    t.__name__ = fn.__name__
    return t


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Flags of ``vl-sitl vehicles``."""
    p.add_argument("-n", type=_count, default=1, help="number of vehicles (default 1)")
    p.add_argument("--speedup", type=_positive, default=1.0,
                   help="simulated time / wall time (default 1)")
    p.add_argument("--base-port", type=_port, default=5760,
                   help="TCP port of vehicle 0; vehicle i uses BASE+10*i (default 5760)")
    p.add_argument("--home", type=_home, default=(43.5632, 1.4805, 150.0),
                   help="LAT,LON,ALT (deg, deg, m AMSL) of the first vehicle")
    p.add_argument("--wind", type=_wind, default=(0.0, 0.0),
                   help="SPEED,DIR: wind in m/s blowing from DIR degrees")
    p.add_argument("--gps-noise", type=_nonneg, default=0.0, metavar="SIGMA",
                   help="GPS horizontal noise standard deviation, m")
    p.add_argument("--seed", type=int, default=0, help="random seed (noise, packet loss)")
    p.add_argument("--airframe", choices=tuple(AIRFRAMES), default=DEFAULT_AIRFRAME, help=AIRFRAME_HELP)
    p.add_argument("--settle", type=_nonneg, default=20.0, metavar="S",
                   help="estimator settle time after boot, simulated s (default 20; "
                        "arming is possible 5 s later)")
    p.add_argument("--spacing", type=_nonneg, default=30.0, metavar="M",
                   help="distance between vehicles on the ground, m (default 30)")
    p.add_argument("--truth", metavar="FILE", help="write the 10 Hz ground truth CSV on exit")
    p.add_argument("--unix-epoch", type=_nonneg, default=None, metavar="T",
                   help="UNIX time the simulated clock starts at (default: now); SYSTEM_TIME = T + simulated s")
    p.add_argument("--loss", type=_wrap(parse_loss), action="append", default=[],
                   metavar="SYSID:P", help="drop each MAVLink packet of SYSID with probability P")
    p.add_argument("--cut", type=_wrap(parse_at), action="append", default=[],
                   metavar="SYSID@T", help="cut SYSID's link at simulated time T")
    p.add_argument("--kill", type=_wrap(parse_at), action="append", default=[],
                   metavar="SYSID@T", help="lose vehicle SYSID at simulated time T")
    p.add_argument("--gps-glitch", type=_wrap(parse_glitch), action="append", default=[],
                   metavar="SYSID@T:N,E[:DUR]",
                   help="shift SYSID's reported position by N,E metres at T (for DUR s)")
    p.add_argument("--gps-loss", type=_wrap(parse_gps_loss), action="append", default=[],
                   metavar="SYSID@T[:DUR]",
                   help="SYSID's GPS loses its fix at T (for DUR s); the estimator dead-reckons")
    p.add_argument("--clock-offset", type=_sysid_value("SECONDS"), action="append", default=[],
                   metavar="SYSID=S", help="SYSID's SYSTEM_TIME is S seconds off the common clock")
    p.add_argument("--clock-rate", type=_sysid_value("RATE", positive=True), action="append", default=[],
                   metavar="SYSID=R", help="SYSID's SYSTEM_TIME runs R times the common clock (1.01: 1 %% fast)")
    p.add_argument("--param", type=_param, action="append", default=[], metavar="NAME=VALUE",
                   help="set an ArduPlane parameter on every vehicle at boot, as ArduPlane's --defaults "
                        "(e.g. FS_GCS_ENABL=1: vl-onboard refuses to fly without the GCS failsafe)")
    p.add_argument("--duration", type=_positive, metavar="S",
                   help="stop after S simulated seconds (default: run until interrupted)")
    p.add_argument("-v", "--verbose", action="store_true", help="log rejected input")


def main(args: argparse.Namespace) -> int:
    """Run the vehicles until SIGINT/SIGTERM (or --duration)."""
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")
    last = args.base_port + 10 * (args.n - 1)
    if last > 65535:
        print(f"vl-sitl vehicles: error: --base-port: {args.n} vehicles need ports up to "
              f"{last} > 65535", file=sys.stderr)
        return 2
    faults = FaultPlan(seed=args.seed)
    for sid, p in args.loss:
        faults.set_loss(sid, p)
    for sid, t in args.cut:
        faults.cut_link(sid, t)
    for sid, t in args.kill:
        faults.kill(sid, t)
    faults.glitches.extend(args.gps_glitch)
    faults.gps_losses.extend(args.gps_loss)
    truth = TruthRecorder() if args.truth else None
    for flag, pairs in (("--clock-offset", args.clock_offset), ("--clock-rate", args.clock_rate)):
        bad = [sid for sid, _ in pairs if sid > args.n]
        if bad:
            print(f"vl-sitl vehicles: error: {flag}: sysid {bad[0]} but only {args.n} vehicles", file=sys.stderr)
            return 2
    swarm = Swarm(args.n, base_port=args.base_port, speedup=args.speedup, home=args.home,
                  wind=args.wind, gps_sigma=args.gps_noise, seed=args.seed,
                  spacing_m=args.spacing, faults=faults, truth=truth, settle_s=args.settle,
                  unix_epoch=args.unix_epoch, clock_offsets=dict(args.clock_offset),
                  clock_rates=dict(args.clock_rate), params=dict(args.param),
                  model=AIRFRAMES[args.airframe]())
    try:
        code = asyncio.run(_serve(swarm, args.duration))
    except OSError as e:
        print(f"vl-sitl vehicles: error: --base-port: cannot listen: {e}", file=sys.stderr)
        return 1
    finally:
        if truth is not None:
            truth.write_csv(args.truth)
    return code


async def _serve(swarm: Swarm, duration: float | None) -> int:
    await swarm.start()
    ports = ", ".join(f"{v.sysid}:{v.port}" for v in swarm.vehicles)
    print(f"vl-sitl: {len(swarm.vehicles)} vehicles (sysid:port {ports}), "
          f"speedup {swarm.clock.speedup:g}", flush=True)
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(NotImplementedError, RuntimeError):
            loop.add_signal_handler(sig, stop.set)
    try:
        if duration is None:
            await stop.wait()
        else:
            wall = duration / swarm.clock.speedup
            with contextlib.suppress(asyncio.TimeoutError):
                await asyncio.wait_for(stop.wait(), wall)
    finally:
        await swarm.stop()
    return 0
