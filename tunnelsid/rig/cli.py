"""``tunnelsid rig serve RIG.toml``: the simulated tunnel as a Modbus server (and its
instrument stream), in the foreground until interrupted."""

from __future__ import annotations

import argparse
import sys


def register(subparsers) -> None:
    from ..cli import add_command

    rig = subparsers.add_parser("rig", help="rig tools: serve the simulated tunnel")
    sub = rig.add_subparsers(dest="rig_command", metavar="RIG_COMMAND")
    p = add_command(
        sub,
        "serve",
        run_serve,
        help="serve the simulated tunnel over Modbus TCP (127.0.0.1 unless --host)",
        description=(
            "Serve the simulated tunnel of RIG.toml as a Modbus TCP server (register map: "
            "tunnelsid/rig/registers.py). --rtu serves RTU frames instead (clients use "
            "socket://HOST:PORT), --rtu-pty over a new pseudo-terminal; --stream-pty adds the "
            "balance conditioner's ASCII stream on a pseudo-terminal."
        ),
    )
    p.add_argument("rig_file", metavar="RIG.toml")
    p.add_argument(
        "--port", type=int, default=None, help="TCP port (default: the rig file's; 0: free)"
    )
    p.add_argument("--host", default="127.0.0.1", help="interface to bind (default 127.0.0.1)")
    p.add_argument("--rtu", action="store_true", help="Modbus RTU framing over the TCP socket")
    p.add_argument("--rtu-pty", action="store_true", help="Modbus RTU on a new pty (path printed)")
    p.add_argument("--stream-pty", action="store_true", help="ASCII balance stream on a new pty")
    p.add_argument("--speed", type=float, default=None, help="sim seconds per wall second")
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--duration", type=float, default=None, help="stop after this many seconds")
    rig.set_defaults(func=lambda args: (rig.print_help(sys.stderr), 2)[1])


def run_serve(args: argparse.Namespace) -> int:
    import time

    from ..cli import emit
    from .config import load_rig_file
    from .server import serve_in_background

    cfg = load_rig_file(args.rig_file)
    port = cfg.transport["port"] if args.port is None else args.port
    handle = serve_in_background(
        cfg,
        port=0 if args.rtu_pty else port,
        host=args.host,
        framer="rtu" if (args.rtu or args.rtu_pty) else "socket",
        rtu_pty=args.rtu_pty,
        stream_pty=args.stream_pty,
        speed=args.speed,
        seed=args.seed,
    )
    payload = {
        "rig": str(args.rig_file),
        "host": handle.host,
        "port": handle.port,
        "framer": "rtu" if (args.rtu or args.rtu_pty) else "socket",
        "rtu_pty": handle.rtu_pty,
        "stream_pty": handle.stream_pty,
    }
    where = handle.rtu_pty or f"{handle.host}:{handle.port}"
    text = f"serving {args.rig_file} (Modbus {payload['framer']}) on {where}"
    if handle.stream_pty:
        text += f"; balance stream on {handle.stream_pty}"
    emit(args, payload, text)
    sys.stderr.write("press Ctrl-C to stop\n")

    def _terminate(signum, frame):  # SIGTERM stops as cleanly as Ctrl-C
        raise KeyboardInterrupt

    import signal

    signal.signal(signal.SIGTERM, _terminate)
    try:
        t_end = None if args.duration is None else time.monotonic() + args.duration
        while t_end is None or time.monotonic() < t_end:
            time.sleep(0.2)
            if not handle.thread.is_alive():
                return 1
    except KeyboardInterrupt:
        pass
    finally:
        handle.stop()
    return 0
