"""`mavsitl echo [KEY]`: print the Zenoh mirror, as a table for humans or JSON lines for scripts.

``mavsitl echo`` subscribes to ``mavsitl/**`` (or KEY, any Zenoh key expression) and prints one row per
sample: key, simulated time and the sample's named fields. The rows keys (state, actuators, sensors)
are decoded from their float64 rows with the schema's columns (mavsitl.link.zenoh_schema), so a
message of several samples prints several rows. ``--json`` prints ``{"key": ..., "payload": {...}}``
per sample instead, the payload as JSON with the documented field names (lists, integers, booleans,
null); ``--count`` counts samples. ``--list`` asks ``mavsitl/*/info`` and prints the vehicles that
answer.

By default it joins as a Zenoh client of ``tcp/127.0.0.1:<7447+instance>`` (the simulator's default
listener), multicast scouting and gossip off; ``--zenoh-connect`` points it at a router instead (as a
client it sees every simulator behind the router); ``--zenoh-listen`` makes it a peer.
A simulator that is not up yet is waited for (one line on stderr says so), for ever or ``--timeout``
seconds; one that restarts is reconnected to by Zenoh itself.
Exit codes: 0 ok, 1 nothing received / no vehicle answered, 2 Zenoh could not be opened (a bad
endpoint or configuration, or no simulator within ``--timeout``).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from typing import Any

from mavsitl.link import zenoh_mirror as M
from mavsitl.link import zenoh_schema as S


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("key", nargs="?", default="mavsitl/**", metavar="KEY",
                        help="key expression to subscribe to (default mavsitl/**)")
    parser.add_argument("--json", action="store_true", help="print JSON lines instead of a table")
    parser.add_argument("--count", type=int, default=None, metavar="N",
                        help="stop after N samples (a rows message holds one or more)")
    parser.add_argument("--duration", type=float, default=None, metavar="S", help="stop after S seconds")
    parser.add_argument("--list", action="store_true",
                        help="list the vehicles on the network (query mavsitl/*/info)")
    parser.add_argument("--timeout", type=_seconds, default=None, metavar="S",
                        help="give up after S seconds without a simulator to connect to (exit 2; default: "
                             "wait for it, like tail -f); with --list, how long to wait for answers "
                             f"(default {LIST_WAIT_S:g} s)")
    parser.add_argument("--instance", type=int, default=0, metavar="N",
                        help="connect to the simulator instance N on this machine (tcp/127.0.0.1:7447+N) "
                             "when no --zenoh-connect/--zenoh-config is given")
    M.add_session_arguments(parser)


LIST_WAIT_S = 2.0


def _seconds(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number of seconds >= 0, got {text!r}") from None
    if not (value >= 0 and math.isfinite(value)):
        raise argparse.ArgumentTypeError(f"expected a number of seconds >= 0, got {text!r}")
    return value


def _open(args: argparse.Namespace, on_wait: Any = None) -> Any:
    """A client of the simulator (or router), waiting for it as long as --timeout allows: a viewer is
    usually started first, and Zenoh reconnects the client by itself when the simulator restarts."""
    import zenoh

    connect = _endpoints(args)
    listen = tuple(args.zenoh_listen) if args.zenoh_listen else (None if args.zenoh_config else ())
    # A client reaches the simulators both directly and through a router; a peer behind a router would
    # need gossip (off) to find the simulators' peers.
    mode = "peer" if listen else "client"
    cfg = M.session_config(zenoh, listen=listen, connect=connect, config_file=args.zenoh_config, mode=mode)
    return zenoh, M.open_session(zenoh, cfg, wait_s=_connect_wait_s(args), endpoints=connect,
                                 on_wait=on_wait)


def _endpoints(args: argparse.Namespace) -> tuple[str, ...]:
    connect = tuple(args.zenoh_connect)
    if not connect and not args.zenoh_config and not args.zenoh_listen:
        connect = M.default_listen(args.instance)
    return connect


def _connect_wait_s(args: argparse.Namespace) -> float | None:
    """--timeout; else a --list or --duration bounds the wait too; else wait for ever."""
    if args.timeout is not None:
        return args.timeout
    if args.list:
        return LIST_WAIT_S
    return args.duration


def _fmt(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:.6g}"
    if isinstance(value, list):
        return "[" + ", ".join(_fmt(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{k}: {_fmt(v)}" for k, v in value.items()) + "}"
    return json.dumps(value) if isinstance(value, str) else str(value)


def _samples(key: str, raw: bytes) -> list[Any]:
    """The samples of one message, as JSON-able values: decoded rows or the JSON object; anything else
    as ``{"raw": text}`` (a key of another program under the same prefix)."""
    try:
        return S.decode(key, raw)
    except ValueError:
        return [{"raw": raw.decode("utf-8", "replace")}]


def _json_line(key: str, sample: Any, dumps: Any = None) -> str:
    return (dumps or _stdlib_dumps)({"key": key, "payload": sample}) + "\n"


def _stdlib_dumps(obj: Any) -> str:
    return json.dumps(obj, separators=(",", ":"))


def _fast_dumps() -> Any:
    """orjson when installed: ~4x less CPU per line, which a subscriber on the simulator's machine
    takes from the simulator."""
    try:
        import orjson
    except ImportError:
        return _stdlib_dumps
    return lambda obj: orjson.dumps(obj).decode()


def _rows(payload: Any) -> list[dict]:
    """The rows a table shows for one sample: the sample itself, or a non-object value wrapped."""
    return [payload] if isinstance(payload, dict) else [{"value": payload}]


def _decode(payload: bytes) -> Any:
    try:
        return json.loads(payload)
    except (UnicodeDecodeError, json.JSONDecodeError):
        return {"raw": payload.decode("utf-8", "replace")}


def _list(args: argparse.Namespace, zenoh: Any, session: Any, out: Any) -> int:
    wait_s = LIST_WAIT_S if args.timeout is None else args.timeout
    replies = session.get("mavsitl/*/info", timeout=wait_s,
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
        zenoh, session = _open(args, on_wait=lambda line: print(f"mavsitl echo: {line}", file=sys.stderr,
                                                                 flush=True))
    except KeyboardInterrupt:
        return 130
    except Exception as exc:  # noqa: BLE001 — report, do not trace back, on a bad endpoint or config
        if M.unreachable(exc):
            where = ", ".join(_endpoints(args)) or "the configured endpoints"
            print(f"mavsitl echo: nothing answered at {where} "
                  f"within {_connect_wait_s(args):g} s (is the simulator running? --timeout waits longer)",
                  file=sys.stderr)
        else:
            print(f"mavsitl echo: cannot open Zenoh: {M.first_line(exc)}", file=sys.stderr)
        return 2
    try:
        if args.list:
            return _list(args, zenoh, session, out)
        # A FIFO drained by this thread: no GIL hand-over from Zenoh's thread per sample (a callback
        # costs the echo, and so a loaded machine's simulator, ~3x more CPU per message).
        sub = session.declare_subscriber(args.key, zenoh.handlers.FifoChannel(4096))
        deadline = time.monotonic() + args.duration if args.duration is not None else None
        n = 0
        dumps = _fast_dumps()
        if not args.json:
            print(f"{'key':<32} {'t [s]':>12}  fields", file=out, flush=True)
        flushed = time.monotonic()
        while args.count is None or n < args.count:
            sample = sub.try_recv()
            now = time.monotonic()
            if sample is None or now - flushed > 0.05:
                out.flush()
                flushed = now
            if sample is None:
                if deadline is not None and now >= deadline:
                    break
                time.sleep(0.002)
                continue
            key, raw = str(sample.key_expr), sample.payload.to_bytes()
            for payload in _samples(key, raw):
                if args.count is not None and n >= args.count:
                    break
                n += 1
                if args.json:
                    out.write(_json_line(key, payload, dumps))
                    continue
                for row in _rows(payload):
                    t = row.get("t_us")
                    ts = f"{t * 1e-6:12.6f}" if isinstance(t, int) else f"{'':>12}"
                    fields = "  ".join(f"{k}={_fmt(v)}" for k, v in row.items() if k != "t_us")
                    print(f"{key:<32} {ts}  {fields}", file=out)
            if deadline is not None and now >= deadline:
                break
        out.flush()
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
