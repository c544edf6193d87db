"""The proposal server: proposal sources behind a WebSocket, for a robot loop on another machine.

Owns the server's settings and their checks (`ServerSettings`: bind address, the shared-secret rule, the
limits), the per-connection session (hello -> welcome -> observe/proposal, `hardware.wire` format), the
per-connection rate limit (`TokenBucket`), the gathering of concurrent requests into one source call
(`Batcher`), the server (`ProposalServer`, asyncio) and a thread that runs one for tests and benchmarks
(`ServerThread`). It loads nothing itself: the sources come from `hardware.served_sources`. No JAX.

Transport: `websockets` (asyncio server) with msgpack messages. websockets enforces the frame size limit
before it buffers a message, answers the HTTP upgrade itself (so an unauthorised client is refused with
HTTP 401 before any WebSocket exists), does keepalive pings, and has a thread-friendly synchronous client
for the robot side; msgpack carries numbers and raw image bytes without text encoding and without pickle.

Security model:

* Binds 127.0.0.1 unless told otherwise. A bind to anything that is not loopback (0.0.0.0, a LAN address,
  a name that resolves beyond loopback) needs a shared-secret token; `ServerSettings` refuses to exist
  without one. The token comes from a file (mode 600) or `$PACO_PROPOSAL_TOKEN`, never the command line
  (`hardware.wire.read_token`). `require_token=True` asks for it on loopback too.
* The client presents it as `Authorization: Bearer TOKEN` in the HTTP upgrade; it is compared in constant
  time (`hmac.compare_digest`); a missing or wrong token gets HTTP 401 and no session. The token
  authenticates, it does not encrypt: across an untrusted network, tunnel the port (ssh -L) or terminate
  TLS in front of it.
* Limits (`ServerSettings`, defaults in brackets): message size [1 MiB] (a larger frame closes the
  connection with 1009, enforced by websockets before buffering), requests per second per connection
  [100, burst 10] (over it: an error reply `rate_limited`, the source is not called; `max_consecutive_refusals`
  [50] refusals in a row close the connection with 1008), connections [8] (more: closed with 1013), a hello
  within [2 s] (else closed with 1008), one request in flight per connection (the session reads the next
  message only after answering), the field limits of `hardware.wire.WireLimits`.
* A message that is malformed, truncated, oversized, non-finite, of the wrong type, or carries the task's
  truth (`TaskTruth`) to a source that is not an oracle is answered with an error reply naming the field and
  the limit, and never reaches the source. A source's reply that is not a proposal of finite numbers is
  answered with an error reply too (`invalid_reply` / `nonfinite`), never sent as a proposal.

Batching: requests of all connections for one source queue in its `Batcher`. When the source is idle the
queue is dispatched at once (or after `batch_window_s`, if set, to gather more); requests that arrive while
a batch is being computed are dispatched together as the next batch, up to `max_batch`. Each source's calls
run in its own single worker thread, so the event loop keeps answering other connections meanwhile.
"""

from __future__ import annotations

import asyncio
import collections
import concurrent.futures
import dataclasses
import hmac
import http
import logging
import math
import threading
from typing import Mapping, Optional, Sequence

from websockets.asyncio.server import ServerConnection, serve
from websockets.exceptions import ConnectionClosed

from hardware import wire
from hardware.served_sources import ServedSource
from hardware.wire import WireError, WireLimits

LOG = logging.getLogger("paco.serve")
DEFAULT_PORT = 8765


@dataclasses.dataclass(frozen=True)
class ServerSettings:
    host: str = "127.0.0.1"
    port: int = DEFAULT_PORT  # 0: any free port (`ProposalServer.port` says which)
    token: Optional[bytes] = dataclasses.field(default=None, repr=False)
    require_token: bool = False  # also on loopback
    limits: WireLimits = WireLimits()
    max_requests_per_s: float = 100.0
    burst: int = 10
    max_consecutive_refusals: int = 50
    max_connections: int = 8
    hello_timeout_s: float = 2.0
    batch_window_s: float = 0.0
    max_batch: int = 16
    ping_interval_s: Optional[float] = 5.0

    def __post_init__(self):
        if not isinstance(self.host, str) or not self.host:
            raise ValueError("ServerSettings.host must be an address or a name (127.0.0.1 for loopback only)")
        if isinstance(self.port, bool) or not isinstance(self.port, int) or not 0 <= self.port <= 65535:
            raise ValueError(f"ServerSettings.port must be an integer in [0, 65535], got {self.port!r}")
        for name, low in (("burst", 1), ("max_consecutive_refusals", 1), ("max_connections", 1), ("max_batch", 1)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < low:
                raise ValueError(f"ServerSettings.{name} must be an integer >= {low}, got {value!r}")
        for name, positive in (("max_requests_per_s", True), ("hello_timeout_s", True), ("batch_window_s", False)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) \
                    or value < 0 or (positive and value == 0):
                raise ValueError(f"ServerSettings.{name} must be a finite number {'> 0' if positive else '>= 0'}, "
                                 f"got {value!r}")
        if self.batch_window_s > 1.0:
            raise ValueError(f"ServerSettings.batch_window_s must be at most 1 s, got {self.batch_window_s}")
        if self.ping_interval_s is not None and not (math.isfinite(self.ping_interval_s) and self.ping_interval_s > 0):
            raise ValueError(f"ServerSettings.ping_interval_s must be > 0 or None, got {self.ping_interval_s!r}")
        if self.token is not None and (not isinstance(self.token, bytes) or len(self.token) < wire.MIN_TOKEN_CHARS):
            raise ValueError(f"ServerSettings.token must be bytes of at least {wire.MIN_TOKEN_CHARS} characters")
        if self.token is None and not wire.is_loopback_host(self.host):
            raise ValueError(f"binding {self.host} (not loopback) needs a shared-secret token: put it in a file "
                             f"(chmod 600) and pass --token-file PATH, or set ${wire.TOKEN_ENV}")
        if self.token is None and self.require_token:
            raise ValueError("require_token is set but no token was given (--token-file PATH or "
                             f"${wire.TOKEN_ENV})")

    @property
    def token_required(self) -> bool:
        return self.token is not None


class TokenBucket:
    """`rate` requests per second with bursts of `burst`, on the caller's clock."""

    def __init__(self, rate: float, burst: int, now: float):
        self.rate, self.burst = float(rate), float(burst)
        self.tokens, self.stamp = float(burst), float(now)

    def take(self, now: float) -> bool:
        self.tokens = min(self.burst, self.tokens + max(0.0, now - self.stamp) * self.rate)
        self.stamp = now
        if self.tokens >= 1.0:
            self.tokens -= 1.0
            return True
        return False


class SourceFailure(Exception):
    """The source raised, or answered a batch with the wrong number of replies."""


class Batcher:
    """Gathers one source's requests and calls `propose_batch` once per batch in a worker thread."""

    def __init__(self, source: ServedSource, settings: ServerSettings, stats: collections.Counter):
        self.source, self.settings, self.stats = source, settings, stats
        self._queue: list = []
        self._running = False
        self._timer: Optional[asyncio.TimerHandle] = None
        self._executor = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix=f"source-{source.name}")
        self.batch_sizes: collections.Counter = collections.Counter()

    async def submit(self, request: wire.ObservationRequest):
        future = asyncio.get_running_loop().create_future()
        self._queue.append((request, future))
        self._kick()
        return await future

    def _kick(self, after_batch: bool = False) -> None:
        if self._running or not self._queue:
            return
        if after_batch or self.settings.batch_window_s == 0 or len(self._queue) >= self.settings.max_batch:
            self._dispatch()
        elif self._timer is None:
            self._timer = asyncio.get_running_loop().call_later(self.settings.batch_window_s, self._dispatch)

    def _dispatch(self) -> None:
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None
        if self._running or not self._queue:
            return
        batch = [(request, future) for request, future in self._queue[:self.settings.max_batch] if not future.done()]
        del self._queue[:self.settings.max_batch]
        if not batch:
            self._kick()
            return
        self._running = True
        asyncio.get_running_loop().create_task(self._run(batch))

    async def _run(self, batch) -> None:
        loop = asyncio.get_running_loop()
        self.batch_sizes[len(batch)] += 1
        self.stats["batches"] += 1
        self.stats["source_calls"] += len(batch)
        try:
            replies = await loop.run_in_executor(self._executor, self.source.propose_batch, [r for r, _ in batch])
            replies = list(replies)
            if len(replies) != len(batch):
                raise SourceFailure(f"source {self.source.name!r} answered {len(replies)} replies to a batch of "
                                    f"{len(batch)}")
        except Exception as error:  # noqa: BLE001 - every waiting request gets an error reply naming it
            failure = error if isinstance(error, SourceFailure) else SourceFailure(
                f"source {self.source.name!r} raised {type(error).__name__}: {error}")
            for _, future in batch:
                if not future.done():
                    future.set_exception(failure)
        else:
            for (_, future), reply in zip(batch, replies, strict=True):
                if not future.done():
                    future.set_result(reply)
        finally:
            self._running = False
            self._kick(after_batch=True)

    def close(self) -> None:
        self._executor.shutdown(wait=False, cancel_futures=True)


def _peer(connection: ServerConnection) -> str:
    address = connection.remote_address
    return f"{address[0]}:{address[1]}" if address else "?"


class ProposalServer:
    """Serves `sources` (by name) on `settings.host:settings.port`; `await start()`, then `await close()`.
    `stats` counts connections, refusals by code, requests, batches and source calls."""

    def __init__(self, sources: Sequence[ServedSource], settings: ServerSettings = ServerSettings()):
        if not sources:
            raise ValueError("ProposalServer needs at least one proposal source")
        names = [source.name for source in sources]
        if len(set(names)) != len(names):
            raise ValueError(f"ProposalServer: a source is named twice in {names}")
        self.settings = settings
        self.sources: Mapping[str, ServedSource] = {source.name: source for source in sources}
        self.stats: collections.Counter = collections.Counter()
        self.batchers = {name: Batcher(source, settings, self.stats) for name, source in self.sources.items()}
        self._active = 0
        self._server = None
        self.port: Optional[int] = None

    @property
    def url(self) -> str:
        host = self.settings.host
        return f"ws://{'[' + host + ']' if ':' in host else host}:{self.port}"

    async def start(self) -> None:
        s = self.settings
        self._server = await serve(self._session, s.host, s.port, subprotocols=[wire.SUBPROTOCOL], compression=None,
                                   process_request=self._authorise, max_size=s.limits.max_message_bytes, max_queue=4,
                                   ping_interval=s.ping_interval_s, ping_timeout=s.ping_interval_s,
                                   open_timeout=s.hello_timeout_s, close_timeout=1.0, server_header=None)
        self.port = self._server.sockets[0].getsockname()[1]

    async def close(self) -> None:
        if self._server is not None:
            self._server.close()
            await self._server.wait_closed()
        for batcher in self.batchers.values():
            batcher.close()

    def _authorise(self, connection: ServerConnection, request):
        """The HTTP upgrade: with a token, `Authorization: Bearer TOKEN` or 401 (nothing else is told)."""
        token = self.settings.token
        if token is None:
            return None
        given = request.headers.get("Authorization", "")
        scheme, _, value = given.partition(" ")
        if scheme != "Bearer" or not hmac.compare_digest(value.strip().encode("utf-8", "replace"), token):
            self.stats["refused_unauthorised"] += 1
            LOG.warning("refused %s: %s token", _peer(connection), "wrong" if given else "missing")
            return connection.respond(http.HTTPStatus.UNAUTHORIZED, "a valid shared-secret token is required\n")
        return None

    async def _session(self, connection: ServerConnection) -> None:
        self._active += 1
        self.stats["connections"] += 1
        try:
            if self._active > self.settings.max_connections:
                self.stats["refused_busy"] += 1
                await connection.close(1013, f"server busy: {self.settings.max_connections} connections at most")
                return
            await self._serve_connection(connection)
        except ConnectionClosed as closed:
            if closed.sent is not None and closed.sent.code == 1009:  # websockets refused an oversized frame
                self.stats["refused_oversized_frame"] += 1
                LOG.warning("%s closed: %s", _peer(connection), closed.sent.reason)
        finally:
            self._active -= 1

    async def _refuse(self, connection: ServerConnection, error: WireError, close: Optional[int] = None) -> None:
        self.stats[f"refused_{error.code}"] += 1
        await connection.send(wire.encode_error(error))
        if close is not None:
            await connection.close(close, str(error)[:120])

    async def _serve_connection(self, connection: ServerConnection) -> None:
        s, peer = self.settings, _peer(connection)
        try:
            first = await asyncio.wait_for(connection.recv(), s.hello_timeout_s)
        except asyncio.TimeoutError:
            self.stats["refused_no_hello"] += 1
            await connection.close(1008, f"no hello within {s.hello_timeout_s} s")
            return
        try:
            hello = wire.decode_hello(first, s.limits)
        except WireError as error:
            await self._refuse(connection, error, close=1008)
            return
        source = self.sources.get(hello.source)
        if source is None:
            await self._refuse(connection, WireError("unknown_source", f"source {hello.source!r} is not served here; "
                                                     f"this server serves: {', '.join(self.sources)}",
                                                     field="source"), close=1008)
            return
        await connection.send(wire.encode_welcome(wire.Welcome(
            source=source.name, oracle=source.oracle, max_message_bytes=s.limits.max_message_bytes,
            max_requests_per_s=s.max_requests_per_s, burst=s.burst, max_frames=s.limits.max_frames,
            max_frame_side=s.limits.max_frame_side)))
        LOG.info("%s connected (%s) for source %s", peer, hello.client, source.name)
        loop = asyncio.get_running_loop()
        bucket = TokenBucket(s.max_requests_per_s, s.burst, loop.time())
        refused_in_row = 0
        batcher = self.batchers[source.name]
        async for message in connection:
            if not bucket.take(loop.time()):
                refused_in_row += 1
                if refused_in_row >= s.max_consecutive_refusals:
                    self.stats["closed_rate"] += 1
                    LOG.warning("%s closed: %d requests in a row over the rate limit", peer, refused_in_row)
                    await connection.close(1008, f"rate limit: {refused_in_row} requests in a row over "
                                                 f"{s.max_requests_per_s:g}/s")
                    return
                await self._refuse(connection, WireError(
                    "rate_limited", f"over the limit of {s.max_requests_per_s:g} requests/s (burst {s.burst}) on "
                                    f"this connection; the source was not called"))
                continue
            refused_in_row = 0
            try:
                request = wire.decode_observation(message, oracle=source.oracle, limits=s.limits)
            except WireError as error:
                await self._refuse(connection, error)
                continue
            self.stats["requests"] += 1
            try:
                reply = await batcher.submit(request)
                data = wire.encode_proposal(request.request_id, reply)
            except SourceFailure as failure:
                await self._refuse(connection, WireError("source_failed", str(failure), request_id=request.request_id))
                continue
            except WireError as error:
                error.request_id = request.request_id
                await self._refuse(connection, error)
                continue
            self.stats["replies"] += 1
            await connection.send(data)


class ServerThread:
    """A `ProposalServer` on its own event loop in a daemon thread: `start()` returns once it listens."""

    def __init__(self, server: ProposalServer):
        self.server = server
        self._loop: Optional[asyncio.AbstractEventLoop] = None
        self._stopped: Optional[asyncio.Event] = None
        self._ready = threading.Event()
        self._error: Optional[BaseException] = None
        self._thread = threading.Thread(target=self._main, name="proposal-server", daemon=True)

    @property
    def url(self) -> str:
        return self.server.url

    def start(self, timeout_s: float = 10.0) -> "ServerThread":
        self._thread.start()
        if not self._ready.wait(timeout_s):
            raise RuntimeError(f"the proposal server did not start within {timeout_s} s")
        if self._error is not None:
            raise self._error
        return self

    def _main(self) -> None:
        asyncio.run(self._serve())

    async def _serve(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._stopped = asyncio.Event()
        try:
            await self.server.start()
        except BaseException as error:  # noqa: BLE001 - handed to start()'s caller
            self._error = error
            self._ready.set()
            return
        self._ready.set()
        try:
            await self._stopped.wait()
        finally:
            await self.server.close()

    def stats(self) -> dict:
        """A copy of the server's counters and batch sizes, read on its event loop."""
        async def read():
            return {"stats": dict(self.server.stats),
                    "batch_sizes": {name: dict(b.batch_sizes) for name, b in self.server.batchers.items()}}
        return asyncio.run_coroutine_threadsafe(read(), self._loop).result(5.0)

    def stop(self, timeout_s: float = 5.0) -> None:
        if self._loop is not None and self._thread.is_alive():
            self._loop.call_soon_threadsafe(self._stopped.set)
        self._thread.join(timeout_s)

    def __enter__(self) -> "ServerThread":
        return self if self._ready.is_set() else self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
