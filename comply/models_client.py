"""Client of the predictor's models queryable: ``comply models list|load|unload|weights``.

:func:`query_models` is the library call (the supervisor's learning procedure can use it too);
:func:`main` is the command. Exit codes: 0 ok, 1 the predictor refused (its error is printed),
2 no predictor answered within ``--timeout`` (or the reply was not valid).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from typing import Any

import zenoh

from common.errors import ComplyError, MessageError
from common.keys import Keys
from common.process import add_common_arguments, session_and_keys
from services.predictor.requests import ModelsRequest, parse_reply

MATCH_POLL_S = 0.01


def query_models(
    session: zenoh.Session, keys: Keys, request: ModelsRequest, timeout_s: float = 10.0
) -> dict[str, Any] | None:
    """Send one request; the first reply as a dict, or None if nobody answered in time.

    Waits until the session knows a queryable on the key (a fresh session learns the routes
    a few ms after it opened; a predictor may still be starting), then sends the request once:
    a request is never repeated (a load is not idempotent in time). ``timeout_s`` [s] covers
    both. Raises MessageError if the reply is not a valid models reply.
    """
    deadline = time.monotonic() + timeout_s
    querier = session.declare_querier(keys.models)
    try:
        while not querier.matching_status.matching:
            if time.monotonic() >= deadline:
                return None
            time.sleep(MATCH_POLL_S)
    finally:
        querier.undeclare()
    remaining = max(deadline - time.monotonic(), 0.1)
    for reply in session.get(keys.models, payload=request.encode(), timeout=remaining):
        if reply.ok is not None:
            return parse_reply(reply.ok.payload.to_bytes())
        raise MessageError(f"the predictor answered with an error: {reply.err.payload!r}")
    return None


def format_reply(reply: dict[str, Any]) -> str:
    """The reply for people: the served set, what the repository holds, errors, warnings."""
    lines = []
    if not reply["ok"]:
        lines.append(f"error: {reply['error']}")
    if reply["warning"]:
        lines.append(f"warning: {reply['warning']}")
    if reply["effective_tick"] is not None:
        lines.append(f"effective from tick {reply['effective_tick']}")
    if reply["models"]:
        lines.append(f"{'served':<24} {'weight':>7} {'window':>6} {'sample [s]':>10} {'since':>8}")
        for m in reply["models"]:
            since = "-" if m["loaded_tick"] is None else str(m["loaded_tick"])
            lines.append(
                f"{m['ref']:<24} {m['weight']:>7.3f} {m['window']:>6} "
                f"{m['sample_period_s']:>10.4g} {since:>8}"
            )
    else:
        lines.append("served: none")
    available = reply["available"]
    lines.append(
        "available: "
        + (", ".join(f"{n} ({', '.join(v)})" for n, v in sorted(available.items())) or "none")
    )
    return "\n".join(lines)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``comply models``."""
    parser.add_argument("op", choices=("list", "load", "unload", "weights"), help="what to do")
    parser.add_argument(
        "target",
        nargs="?",
        default=None,
        help="load / unload: name or name@vN; weights: comma-separated weights, one per "
        "served model in order",
    )
    parser.add_argument(
        "--timeout", type=float, default=10.0, help="seconds to wait for the predictor"
    )
    parser.add_argument("--json", action="store_true", help="print the raw reply as JSON")
    add_common_arguments(parser, service=False)


def request_of(args: argparse.Namespace) -> ModelsRequest:
    """The request the command line asks for; MessageError naming what is wrong."""
    if args.op == "list":
        if args.target is not None:
            raise MessageError("list takes no argument")
        return ModelsRequest("list")
    if args.target is None:
        raise MessageError(f"{args.op} needs an argument")
    if args.op == "weights":
        try:
            weights = tuple(float(x) for x in args.target.split(",") if x.strip())
        except ValueError:
            raise MessageError(
                f"weights {args.target!r}: expected comma-separated numbers"
            ) from None
        return ModelsRequest("weights", weights=weights)
    return ModelsRequest(args.op, ref=args.target)


def main(args: argparse.Namespace) -> int:
    """``comply models ...``: one request, its reply printed; exit 0 / 1 / 2."""
    try:
        request = request_of(args)
    except MessageError as exc:
        print(f"comply models: {exc}", file=sys.stderr)
        return 2
    try:
        session, keys = session_and_keys(args)
    except ComplyError as exc:
        print(f"comply models: {exc}", file=sys.stderr)
        return 2
    try:
        reply = query_models(session, keys, request, args.timeout)
    except MessageError as exc:
        print(f"comply models: {exc}", file=sys.stderr)
        return 2
    finally:
        session.close()
    if reply is None:
        print(
            f"comply models: no predictor answered on {keys.models} within {args.timeout:g} s",
            file=sys.stderr,
        )
        return 2
    print(json.dumps(reply, indent=2) if args.json else format_reply(reply))
    if not reply["ok"]:
        if args.json:
            print(f"error: {reply['error']}", file=sys.stderr)
        return 1
    return 0
