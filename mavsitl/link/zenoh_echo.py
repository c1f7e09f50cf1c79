"""`mavsitl echo [KEY]`: print the Zenoh mirror, as a table for humans or JSON lines for scripts.

``mavsitl echo`` subscribes to ``mavsitl/**`` (or KEY, any Zenoh key expression) and prints one row per
sample: key, simulated time and the payload's fields. ``--json`` prints ``{"key": ..., "payload": {...}}``
per line instead. ``--list`` asks ``mavsitl/*/info`` and prints the vehicles that answer.

By default it joins as a Zenoh client of ``tcp/127.0.0.1:<7447+instance>`` (the simulator's default
listener), multicast scouting and gossip off; ``--zenoh-connect`` points it at a router instead (as a
client it sees every simulator behind the router); ``--zenoh-listen`` makes it a peer.
Exit codes: 0 ok, 1 nothing received / no vehicle answered, 2 Zenoh could not be opened.
"""

from __future__ import annotations

import argparse
import json
import queue
import sys
import time
from typing import Any

from mavsitl.link import zenoh_mirror as M


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("key", nargs="?", default="mavsitl/**", metavar="KEY",
                        help="key expression to subscribe to (default mavsitl/**)")
    parser.add_argument("--json", action="store_true", help="print JSON lines instead of a table")
    parser.add_argument("--count", type=int, default=None, metavar="N", help="stop after N samples")
    parser.add_argument("--duration", type=float, default=None, metavar="S", help="stop after S seconds")
    parser.add_argument("--list", action="store_true",
                        help="list the vehicles on the network (query mavsitl/*/info)")
    parser.add_argument("--timeout", type=float, default=2.0, metavar="S",
                        help="how long --list waits for answers (default 2 s)")
    parser.add_argument("--instance", type=int, default=0, metavar="N",
                        help="connect to the simulator instance N on this machine (tcp/127.0.0.1:7447+N) "
                             "when no --zenoh-connect/--zenoh-config is given")
    M.add_session_arguments(parser)


def _open(args: argparse.Namespace) -> Any:
    import zenoh

    connect = tuple(args.zenoh_connect)
    if not connect and not args.zenoh_config and not args.zenoh_listen:
        connect = M.default_listen(args.instance)
    listen = tuple(args.zenoh_listen) if args.zenoh_listen else (None if args.zenoh_config else ())
    # A client reaches the simulators both directly and through a router; a peer behind a router would
    # need gossip (off) to find the simulators' peers.
    mode = "peer" if listen else "client"
    cfg = M.session_config(zenoh, listen=listen, connect=connect, config_file=args.zenoh_config, mode=mode)
    return zenoh, zenoh.open(cfg)


def _fmt(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:.6g}"
    if isinstance(value, list):
        return "[" + ", ".join(_fmt(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{k}: {_fmt(v)}" for k, v in value.items()) + "}"
    return json.dumps(value) if isinstance(value, str) else str(value)


def _decode(payload: bytes) -> Any:
    try:
        return json.loads(payload)
    except (UnicodeDecodeError, json.JSONDecodeError):
        return {"raw": payload.decode("utf-8", "replace")}


def _list(args: argparse.Namespace, zenoh: Any, session: Any, out: Any) -> int:
    replies = session.get("mavsitl/*/info", timeout=args.timeout,
                          consolidation=zenoh.ConsolidationMode.NONE)
    found = []
    for reply in replies:
        if reply.ok is None:
            continue
        info = _decode(reply.ok.payload.to_bytes())
        found.append(info)
    found.sort(key=lambda i: str(i.get("vehicle")))
    for info in found:
        if args.json:
            print(json.dumps(info), file=out, flush=True)
        else:
            print(f"{info.get('vehicle', '?'):<16} airframe={info.get('airframe', '?'):<10} "
                  f"t={info.get('t_us', 0) * 1e-6:.3f} s  keys={len(info.get('keys', {}))}",
                  file=out, flush=True)
    if not found:
        print("no vehicle answered mavsitl/*/info", file=sys.stderr)
    return 0 if found else 1


def main(args: argparse.Namespace, out: Any = None) -> int:
    out = out or sys.stdout
    try:
        zenoh, session = _open(args)
    except Exception as exc:  # noqa: BLE001 — report, do not trace back, on a bad endpoint or config
        print(f"mavsitl echo: cannot open Zenoh: {exc}", file=sys.stderr)
        return 2
    try:
        if args.list:
            return _list(args, zenoh, session, out)
        samples: queue.SimpleQueue = queue.SimpleQueue()
        sub = session.declare_subscriber(
            args.key, lambda s: samples.put((str(s.key_expr), s.payload.to_bytes())))
        deadline = time.monotonic() + args.duration if args.duration is not None else None
        n = 0
        if not args.json:
            print(f"{'key':<32} {'t [s]':>12}  fields", file=out, flush=True)
        while args.count is None or n < args.count:
            wait = None if deadline is None else deadline - time.monotonic()
            if wait is not None and wait <= 0:
                break
            try:
                key, raw = samples.get(timeout=0.2 if wait is None else min(wait, 0.2))
            except queue.Empty:
                continue
            payload = _decode(raw)
            n += 1
            if args.json:
                print(json.dumps({"key": key, "payload": payload}), file=out, flush=True)
            else:
                t = payload.get("t_us") if isinstance(payload, dict) else None
                ts = f"{t * 1e-6:12.6f}" if isinstance(t, int) else f"{'':>12}"
                fields = "  ".join(f"{k}={_fmt(v)}" for k, v in payload.items() if k != "t_us")
                print(f"{key:<32} {ts}  {fields}", file=out, flush=True)
        sub.undeclare()
        return 0 if n else 1
    except KeyboardInterrupt:
        return 0
    except BrokenPipeError:
        return 0
    finally:
        M.close_session(session, 2.0)


if __name__ == "__main__":
    _p = argparse.ArgumentParser(prog="mavsitl echo", description="Print the Zenoh mirror.")
    add_arguments(_p)
    sys.exit(main(_p.parse_args()))
