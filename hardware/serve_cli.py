"""`paco serve proposal`: run a proposal server (`hardware.proposal_server`) from the command line.

Owns the server's options and their checks (every bad option named with what it accepts, before anything
binds), loading the sources by name from `hardware.served_sources` (and `--plugin MODULE`s that register
more), the ready line and the shutdown on SIGINT/SIGTERM. No JAX. `paco serve ...` (`experiments.cli`)
delegates here, as `python -m hardware.serve_cli ...` does.

    paco serve proposal --source oracle --source nonsemantic --host 127.0.0.1 --port 8765
    paco serve proposal --source nonsemantic --host 0.0.0.0 --port 8765 --token-file ~/.paco-token

The sources are built for the paper's default shield config (`SERVED_CONFIG`, the one `paco robot run`'s loop
runs with): the server has no loop of its own to take one from.

Once it listens it prints one line, `listening on ws://HOST:PORT sources=... token=required|none`, and
flushes (with `--port 0` that line says which port it got). The token is read from `--token-file` (mode
600) or `$PACO_PROPOSAL_TOKEN`; there is deliberately no option to pass it on the command line.
"""

from __future__ import annotations

import argparse
import asyncio
import importlib
import logging
import math
import signal
import sys
from pathlib import Path
from typing import Optional, Sequence

from hardware import served_sources, wire
from hardware.proposal_server import DEFAULT_PORT, ProposalServer, ServerSettings
from hardware.wire import WireLimits
from paco_jax.config import ShieldConfig

READY_PREFIX = "listening on "
SERVED_CONFIG = ShieldConfig()  # the paper's defaults: hardware.loop.LoopSettings().shield


class UsageError(Exception):
    pass


def build_parser() -> argparse.ArgumentParser:
    # allow_abbrev=False: `--token SECRET` must not be taken for `--token-file SECRET` (and echoed in an error)
    parser = argparse.ArgumentParser(prog="paco serve", description="Serve proposal sources to robot loops over a "
                                     "WebSocket (msgpack messages; see hardware/wire.py).", allow_abbrev=False)
    commands = parser.add_subparsers(dest="action", required=True)
    sub = commands.add_parser("proposal", help="serve one or more proposal sources", allow_abbrev=False)
    sub.add_argument("--source", action="append", default=None,
                     help="a registered source (repeatable; default oracle): " + ", ".join(served_sources.source_names()))
    sub.add_argument("--checkpoint", type=Path, default=None, help="checkpoint of a source that takes one")
    sub.add_argument("--plugin", action="append", default=[], help="import MODULE first (it registers sources)")
    sub.add_argument("--host", default="127.0.0.1", help="bind address (default 127.0.0.1: this machine only; "
                     "anything else needs a token)")
    sub.add_argument("--port", default=str(DEFAULT_PORT), help=f"TCP port, 0 for any free one (default {DEFAULT_PORT})")
    sub.add_argument("--token-file", type=Path, default=None,
                     help=f"file (chmod 600) holding the shared secret; else ${wire.TOKEN_ENV}")
    sub.add_argument("--require-token", action="store_true", help="require the token on loopback too")
    sub.add_argument("--max-message-bytes", default=str(WireLimits().max_message_bytes),
                     help="largest message accepted (default 1 MiB)")
    sub.add_argument("--max-rate", default="100", help="requests per second per connection (default 100)")
    sub.add_argument("--burst", default="10", help="requests a connection may send at once (default 10)")
    sub.add_argument("--max-connections", default="8", help="connections at once (default 8)")
    sub.add_argument("--batch-window-ms", default="0",
                     help="wait this long to gather requests when the source is idle (default 0: batch only what "
                          "queues while the source is busy)")
    sub.add_argument("--max-batch", default="16", help="requests per source call at most (default 16)")
    sub.add_argument("--quiet", action="store_true", help="log warnings only")
    return parser


def _number(option: str, text: str, low: float, high: float, integer: bool = False):
    try:
        value = int(text) if integer else float(text)
    except (TypeError, ValueError):
        kind = "an integer" if integer else "a number"
        raise UsageError(f"{option} must be {kind} in [{low:g}, {high:g}], got {text!r}") from None
    if not (math.isfinite(value) and low <= value <= high):
        raise UsageError(f"{option} must be in [{low:g}, {high:g}], got {text!r}")
    return value


def check_options(args: argparse.Namespace, environ=None):
    """(sources loaded, ServerSettings); raises UsageError naming the option."""
    for module in args.plugin:
        try:
            importlib.import_module(module)
        except ImportError as error:
            raise UsageError(f"--plugin {module}: cannot import it ({error})") from None
    names = args.source or ["oracle"]
    if len(set(names)) != len(names):
        raise UsageError(f"--source names a source twice: {names}")
    unknown = [name for name in names if name not in served_sources.SOURCES]
    if unknown:
        raise UsageError(f"--source {unknown[0]!r} is not registered; choose from: "
                         + ", ".join(served_sources.source_names()))
    if args.checkpoint is not None and len(names) != 1:
        raise UsageError("--checkpoint goes with exactly one --source")
    try:
        token = wire.read_token(args.token_file, environ=environ)
    except ValueError as error:
        raise UsageError(str(error)) from None
    try:
        limits = WireLimits(max_message_bytes=_number("--max-message-bytes", args.max_message_bytes, 4096, 1 << 30, True))
        settings = ServerSettings(
            host=args.host, port=_number("--port", args.port, 0, 65535, True), token=token,
            require_token=args.require_token, limits=limits,
            max_requests_per_s=_number("--max-rate", args.max_rate, 0.1, 100_000),
            burst=_number("--burst", args.burst, 1, 10_000, True),
            max_connections=_number("--max-connections", args.max_connections, 1, 1024, True),
            batch_window_s=_number("--batch-window-ms", args.batch_window_ms, 0, 1000) / 1e3,
            max_batch=_number("--max-batch", args.max_batch, 1, 4096, True))
    except ValueError as error:
        raise UsageError(str(error).replace("ServerSettings.", "")) from None
    sources = []
    for name in names:
        try:
            sources.append(served_sources.load_source(name, args.checkpoint, config=SERVED_CONFIG))
        except ValueError as error:
            raise UsageError(f"--source: {error}") from None
    return sources, settings


async def serve_until_signalled(server: ProposalServer, out) -> None:
    await server.start()
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for signum in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(signum, stop.set)
    sources = ",".join(f"{s.name}{'(oracle)' if s.oracle else ''}" for s in server.sources.values())
    print(f"{READY_PREFIX}{server.url} sources={sources} token={'required' if server.settings.token_required else 'none'}",
          file=out, flush=True)
    try:
        await stop.wait()
    finally:
        await server.close()


def main(argv: Optional[Sequence[str]] = None, out=None, environ=None) -> int:
    out = sys.stdout if out is None else out
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        sources, settings = check_options(args, environ)
    except UsageError as error:
        parser.exit(2, f"paco serve: error: {error}\n")
    logging.basicConfig(level=logging.WARNING if args.quiet else logging.INFO, stream=sys.stderr,
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")
    server = ProposalServer(sources, settings)
    try:
        asyncio.run(serve_until_signalled(server, out))
    except OSError as error:
        parser.exit(1, f"paco serve: error: cannot listen on {settings.host}:{settings.port}: {error.strerror or error}\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
