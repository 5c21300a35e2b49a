"""``gtmms plant``, ``gtmms online``, ``gtmms history``, ``gtmms replay``, ``gtmms certs``.

Registered by :func:`gtmms_casadi.cli.build_parser` (it imports this module and calls
:func:`register`).  Exit codes as the rest of the CLI: 2 bad input (a tag file naming a node
that does not exist or has the wrong data type, units that do not convert, an endpoint that
does not answer, a certificate that does not load: the node, key or endpoint named, before
anything is written), 3 solver failure, 130 interrupted (the client drops the enable it
holds and closes its session first; SIGTERM does the same and exits 143).  asyncua's loggers are kept at ERROR unless
``--verbose``.
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import math
import sys
from pathlib import Path

from gtmms_casadi.errors import InputError


def _quiet(verbose: bool) -> None:
    logging.getLogger("asyncua").setLevel(logging.INFO if verbose else logging.CRITICAL)
    if verbose:
        logging.basicConfig(level=logging.INFO)


def _err(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def _loop(args):
    """The closed-loop machinery (plant config + scenario) both commands share."""
    from gtmms_casadi.config import load_config
    from gtmms_casadi.mill import MillModel
    from ocp.closed_loop import ClosedLoop
    from ocp.scenario import resolve_scenario

    config = load_config(args.config)       # a mill or a circuit, as gtmms mpc
    sc = resolve_scenario(args.scenario, config)
    return ClosedLoop(MillModel(config), sc)


def _check_files(outputs, inputs, exact=()) -> None:
    """The outputs checked as every command checks them (:func:`gtmms_casadi.outputs.
    check_outputs`: suffix, folder exists and is writable, not a directory, not one of
    ``inputs``, no two the same file), before any work; ``exact``: (option, suffix) pairs of
    outputs that take one format only (``--csv`` a .csv, ``--parquet`` a .parquet)."""
    import os

    from gtmms_casadi.outputs import check_outputs

    inputs = [str(i) for i in inputs if i is not None]
    for out in outputs:      # an input named as the output: said so whatever its suffix
        for item in inputs:
            if out.path and os.path.exists(out.path) and os.path.exists(item) and \
                    os.path.samefile(out.path, item):
                raise InputError(f"{out.option} {out.path}: is one of the command's inputs "
                                 f"({item}); write the output to another file")
    check_outputs(outputs, inputs)
    for out in outputs:
        for option, suffix in exact:
            if out.option == option and out.path is not None and \
                    Path(out.path).suffix.lower() != suffix:
                raise InputError(f"{option} {out.path}: the file name must end in {suffix}")


def _check_historian(path: str, inputs) -> None:
    """``--historian``: a file (appended to if it exists) in a folder that exists, not a
    directory and not one of the command's inputs (InputError, exit 2, before connecting)."""
    import os

    p = Path(path)
    where = f"--historian {path}"
    if p.is_dir():
        raise InputError(f"{where}: is a directory; give a file name inside it")
    folder = p.parent if str(p.parent) else Path(".")
    if not folder.is_dir():
        raise InputError(f"{where}: the folder {folder} does not exist (create it first)")
    for item in inputs:
        if item and p.exists() and os.path.exists(item) and os.path.samefile(p, item):
            raise InputError(f"{where}: is one of the command's inputs ({item}); "
                             "write the historian to another file")


def _positive(value, option):
    if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
        raise InputError(f"{option} must be a finite number > 0, got {value}")


# ------------------------------------------------------------------ security options
def _add_security(p, server: bool):
    p.add_argument("--security", choices=("none", "sign-encrypt"), default="none",
                   help="OPC UA security: none (loopback only) or Basic256Sha256 "
                        "SignAndEncrypt with certificates (gtmms certs)")
    p.add_argument("--cert", metavar="FILE", help="this side's certificate (DER)")
    p.add_argument("--key", metavar="FILE", help="this side's private key (PEM, owner-only)")
    if server:
        p.add_argument("--trust", metavar="DIR", help="directory of trusted client certificates")
        p.add_argument("--users-file", metavar="FILE",
                       help="user names and passwords, lines name:password (owner-only)")
    else:
        p.add_argument("--server-cert", metavar="FILE", help="the server's certificate (DER)")
        p.add_argument("--user", metavar="NAME",
                       help="user name; the password from $GTMMS_OPCUA_PASSWORD or "
                            "--password-file")
        p.add_argument("--password-file", metavar="FILE", help="the password (owner-only)")
    p.add_argument("--insecure-remote", action="store_true",
                   help="allow --security none on an address other than loopback")
    p.add_argument("--verbose", action="store_true", help="asyncua's log messages")


def _security(args, server: bool):
    from .security import ClientSecurity, ServerSecurity, check_plain, read_password, read_users

    url = args.serve if server else args.connect
    option = "--serve" if server else "--connect"
    secure = args.security == "sign-encrypt"
    check_plain(url, option, secure, args.insecure_remote)
    if not secure:
        return None
    for opt in ("cert", "key") + (("trust", "users_file") if server else ()):
        if getattr(args, opt) is None:
            raise InputError(f"--security sign-encrypt needs --{opt.replace('_', '-')}")
    if server:
        return ServerSecurity(args.cert, args.key, args.trust, read_users(args.users_file))
    pw = read_password(args.password_file) if args.user else None
    return ClientSecurity(args.cert, args.key, args.server_cert, args.user, pw)


# ------------------------------------------------------------------ gtmms plant
def cmd_plant(args) -> int:
    from .plant import parse_fault, serve
    from .security import endpoint_host

    from gtmms_casadi.outputs import Output

    _quiet(args.verbose)
    _check_files([Output("--record", args.record, "table")],
                 [args.config, args.scenario, args.cert, args.key, args.users_file],
                 exact=[("--record", ".csv")])
    host, _ = endpoint_host(args.serve, "--serve")
    security = _security(args, server=True)
    _positive(args.speed, "--speed")
    _positive(args.sync_timeout_s, "--sync-timeout-s")
    faults = [parse_fault(f) for f in args.fault or []]
    loop = _loop(args)
    hours = loop.sc.hours if args.hours is None else args.hours
    _positive(hours, "--hours")

    def ready(url):
        print(f"READY {url}", flush=True)

    asyncio.run(serve(loop, args.serve, speed=args.speed, hours=hours, sync=args.sync,
                      sync_timeout_s=args.sync_timeout_s, enable=args.enable, faults=faults,
                      p80_dead_time_min=args.p80_dead_time_min, record=args.record,
                      security=security, ready=ready))
    return 0


# ------------------------------------------------------------------ gtmms online
def _delays(items):
    out = {}
    for it in items or []:
        try:
            k, s = it.split(":")
            out[int(k)] = float(s)
        except ValueError:
            raise InputError(f"--delay-solve {it!r}: expected CYCLE:SECONDS") from None
    return out


def cmd_online(args) -> int:
    from .client import Endpoint, OnlineSession
    from .controller import OnlineController
    from .historian import Historian
    from .security import endpoint_host
    from .tags import load_tags

    _quiet(args.verbose)
    endpoint_host(args.connect, "--connect")
    tags = load_tags(args.tags)
    security = _security(args, server=False)
    if args.mode not in ("advisory", "closed-loop"):
        raise InputError(f"--mode: advisory or closed-loop, got {args.mode!r}")
    if args.hours is not None:
        _positive(args.hours, "--hours")
    if args.samples is not None and args.samples < 1:
        raise InputError(f"--samples must be a whole number >= 1, got {args.samples}")
    _positive(args.timeout_s, "--timeout-s")
    _positive(args.stall_s, "--stall-s")
    if args.historian is None:
        _err("gtmms online: no --historian: the samples are not recorded")
    else:
        _check_historian(args.historian, [args.config, args.tags, args.scenario,
                                          args.cert, args.key, args.password_file])
    loop = _loop(args)
    tol = {n: t.frozen_tolerance for n, t in tags.measured.items()}
    if not (0 < args.hardness_band < 1):
        raise InputError(f"--hardness-band: a fraction in (0, 1), got {args.hardness_band}")
    ctrl = OnlineController(loop, mode=args.mode, quality=tags.quality,
                            estimator=args.estimator, tolerances=tol,
                            hardness_band=args.hardness_band, tags=tags)
    sc = loop.sc
    meta = {"config": str(args.config), "scenario": sc.name, "tags": str(args.tags),
            "mode": args.mode, "endpoint": args.connect,
            "limits": {"feed_min_tph": sc.feed_min_tph, "feed_max_tph": sc.feed_max_tph,
                       "feed_step_tph": sc.feed_step_tph, "max_filling": sc.max_filling,
                       "max_power_kw": loop.max_power, "p80_max_mm": sc.p80_max_mm}}
    hist_path = args.historian or ":memory:"
    session_args = dict(hours=args.hours, samples=args.samples, delay_at=_delays(args.delay_solve),
                        log=_err)
    ep = Endpoint(args.connect, timeout_s=args.timeout_s, security=security)

    terminated = []

    async def main():
        import signal

        task = asyncio.current_task()

        def on_sigterm():       # a service manager's stop: as Ctrl-C (the enable dropped)
            terminated.append(True)
            task.cancel()

        asyncio.get_running_loop().add_signal_handler(signal.SIGTERM, on_sigterm)
        session = OnlineSession(ctrl, tags, ep, None, **session_args)
        await session.connect(first=True)    # nodes and types checked before any write
        try:
            session.hist = hist = Historian(hist_path, meta)
        except BaseException:
            await _close(session)
            raise
        try:
            await session.run(stall_s=args.stall_s)
        finally:
            hist.close()

    try:
        asyncio.run(main())
    except asyncio.CancelledError:
        if not terminated:
            raise
        _err("gtmms: terminated (SIGTERM): the enable dropped, the session closed")
        return 143
    return 0


async def _close(session):
    from .client import _quiet_disconnect

    await _quiet_disconnect(session.client)
    session.client = None


# ------------------------------------------------------------------ gtmms history
def cmd_history(args) -> int:
    from gtmms_casadi.outputs import Output

    from .historian import export, plot_history, read_history

    if Path(args.file).is_dir():
        raise InputError(f"{args.file}: is a directory, not a historian file (give the "
                         ".sqlite file gtmms online --historian wrote)")
    _check_files([Output("--csv", args.csv, "table"), Output("--parquet", args.parquet, "table"),
                  Output("--plot", args.plot, "figure")], [args.file],
                 exact=[("--csv", ".csv"), ("--parquet", ".parquet")])
    cols, meta, events = read_history(args.file)
    n = len(cols.get("sample", []))
    print(f"{args.file}: {n} samples, {len(events)} events; mode {meta.get('mode')}, "
          f"scenario {meta.get('scenario')}")
    for out in (args.csv, args.parquet):
        if out:
            export(cols, out)
            print(f"  wrote {out}")
    if args.plot:
        if n == 0:
            raise InputError(f"{args.file}: no samples to plot")
        name = Path(str(meta.get("config"))).name
        plot_history(cols, meta, args.plot, title=f"{name} | scenario {meta.get('scenario')}")
        print(f"  plot: {args.plot}")
    return 0


# ------------------------------------------------------------------ gtmms replay
def cmd_replay(args) -> int:
    from gtmms_casadi.outputs import Output

    from .replay import GRID_TOLERANCE, replay
    from .tags import load_tags

    _check_files([Output("--out", args.out, "table"), Output("--plot", args.plot, "figure")],
                 [args.config, args.data, args.tags, args.scenario])
    tags = load_tags(args.tags)
    loop = _loop(args)
    res = replay(loop, tags, args.data, out=args.out, plot=args.plot,
                 estimator=args.estimator)
    why = ", ".join(f"{n} {k}" for k, n in sorted(res["why"].items()))
    print(f"replay of {args.data}: {res['samples']} samples on the {loop.sc.sample_min:g} min "
          f"grid, {res['gaps']} without usable data, {res['flagged']} measurements not used"
          + (f" ({why})" if why else "") + f"; wrote {args.out}"
          + (f", plot {args.plot}" if args.plot else ""))
    if res["unused_rows"]:
        print(f"  {res['unused_rows']} of {res['rows']} rows not used: more than one row "
              f"between two grid times (each grid time takes the last row at or before it, "
              f"within {100 * GRID_TOLERANCE:g} % of the sample time)")
    return 0


# ------------------------------------------------------------------ gtmms certs
def cmd_certs(args) -> int:
    from .security import make_certs

    files = asyncio.run(make_certs(args.dir, host=args.host, force=args.force))
    for f in files:
        print(f)
    print(f"copy {Path(args.dir) / 'client_cert.der'} into the plant's --trust directory")
    return 0


def register(subparsers):
    from gtmms_casadi.cli import subcommand

    p = subcommand(subparsers, "plant", "virtual plant: the model on an OPC UA server",
                   "Runs the mill model as a plant at N times real time behind an OPC UA "
                   "server: writable set-points, noisy measurements with status codes, the "
                   "scenario's disturbances, a clock (docs/online.md).")
    p.add_argument("config", metavar="CONFIG.toml", help="plant configuration (mill or circuit)")
    p.add_argument("--scenario", metavar="NAME|FILE", help="disturbances, noise and limits "
                                                           "(default silicate_ramp)")
    p.add_argument("--serve", required=True, metavar="opc.tcp://127.0.0.1:PORT",
                   help="endpoint to serve (port 0: any free one, printed on the READY line)")
    p.add_argument("--speed", type=float, default=1.0, metavar="N", help="N x real time")
    p.add_argument("--hours", type=float, metavar="H", help="plant time to run (default: the "
                                                             "scenario's), then hold")
    p.add_argument("--sync", action="store_true",
                   help="advance a sample only once the client acknowledged it (Plant.APC.Ack), "
                        "at most --sync-timeout-s: reproducible studies")
    p.add_argument("--sync-timeout-s", type=float, default=120.0, metavar="S",
                   help="with --sync: the longest wait for the client's acknowledgement, "
                        "seconds, before the plant advances anyway")
    p.add_argument("--enable", action="store_true", help="the APC enable set at the start")
    p.add_argument("--p80-dead-time-min", type=float, default=0.0, metavar="MIN",
                   help="the particle-size analyser's dead time")
    p.add_argument("--fault", action="append", metavar="TAG:KIND:FROM_H-TO_H",
                   help="inject a fault: power|weight|p80|bearing|sump, "
                        "bad|uncertain|nan|frozen|stale")
    p.add_argument("--record", metavar="FILE.csv", help="the plant's true trends per sample")
    _add_security(p, server=True)
    p.set_defaults(func=cmd_plant)

    o = subcommand(subparsers, "online", "soft sensor and MPC online over OPC UA",
                   "Each plant sample: reads the tags, runs the estimator, writes the "
                   "estimates, runs the MPC and writes the advised (advisory) or the applied "
                   "(closed-loop, while the plant's enable is set) set-points; every sample "
                   "to the historian (docs/online.md).")
    o.add_argument("config", metavar="CONFIG.toml", help="the controller's plant model")
    o.add_argument("--scenario", metavar="NAME|FILE", help="limits, rate limits, noise, "
                                                           "controller settings")
    o.add_argument("--connect", required=True, metavar="opc.tcp://HOST:PORT",
                   help="the plant's (or control system's) OPC UA endpoint")
    o.add_argument("--tags", required=True, metavar="TAGS.toml",
                   help="model variables to node ids, with units and scaling (examples/online)")
    o.add_argument("--mode", default="advisory", choices=("advisory", "closed-loop"),
                   help="advisory: advised set-points to the advisory tags, nothing else "
                        "written; closed-loop: the set-points, while the plant's enable is set")
    o.add_argument("--historian", metavar="FILE.sqlite", help="SQLite historian (WAL)")
    o.add_argument("--estimator", default="ekf", choices=("ekf", "mhe"),
                   help="extended Kalman filter or moving-horizon estimation")
    o.add_argument("--hardness-band", type=float, default=0.08, metavar="FRACTION",
                   help="the calibrated band of the ore's hardness factor (1 +- FRACTION): "
                        "the estimate outside it raises the drift alarm")
    o.add_argument("--hours", type=float, metavar="H", help="stop at this plant time")
    o.add_argument("--samples", type=int, metavar="N", help="stop after N samples")
    o.add_argument("--timeout-s", type=float, default=4.0, metavar="S",
                   help="OPC UA request timeout")
    o.add_argument("--stall-s", type=float, default=600.0, metavar="S",
                   help="warn when the plant's clock does not move for S seconds")
    o.add_argument("--delay-solve", action="append", metavar="CYCLE:SECONDS",
                   help=argparse.SUPPRESS)      # fault tests: the CYCLE-th solve (from 0) made late
    _add_security(o, server=False)
    o.set_defaults(func=cmd_online)

    h = subcommand(subparsers, "history", "the online historian: trends and exports")
    h.add_argument("file", metavar="FILE.sqlite", help="a historian written by gtmms online")
    h.add_argument("--plot", metavar="FILE.png",
                   help="trends of feed, load, power and P80 with their limits")
    h.add_argument("--csv", metavar="FILE.csv", help="every sample, one row each, as CSV")
    h.add_argument("--parquet", metavar="FILE.parquet", help="the same as Parquet")
    h.set_defaults(func=cmd_history)

    r = subcommand(subparsers, "replay", "the soft sensor over recorded data",
                   "Runs the estimator and the MPC (advisory) over a historian export: a time "
                   "column (hours, or ISO 8601) and one column per tag.")
    r.add_argument("config", metavar="CONFIG.toml", help="the soft sensor's plant model")
    r.add_argument("data", metavar="DATA.csv|DATA.parquet",
                   help="recorded data: a time column and one column per tag")
    r.add_argument("--tags", required=True, metavar="TAGS.toml",
                   help="the tag file naming the data's columns, units and scaling")
    r.add_argument("--scenario", metavar="NAME|FILE",
                   help="limits, noise and controller settings (as gtmms online)")
    r.add_argument("--estimator", default="ekf", choices=("ekf", "mhe"),
                   help="extended Kalman filter or moving-horizon estimation")
    r.add_argument("--out", required=True, metavar="FILE.csv|FILE.parquet",
                   help="the estimates and advised moves per sample")
    r.add_argument("--plot", metavar="FILE.png", help="trends of the estimates and moves")
    r.set_defaults(func=cmd_replay)

    c = subcommand(subparsers, "certs", "self-signed OPC UA certificates for plant and client")
    c.add_argument("dir", metavar="DIR", help="folder for the plant's and the client's key pairs")
    c.add_argument("--host", default="127.0.0.1", help="host name in the certificates")
    c.add_argument("--force", action="store_true", help="replace certificates already there")
    c.set_defaults(func=cmd_certs)
