"""The robot side of a remote proposal service: a service object the loop's `AsyncClient` calls like any other.

Owns `RemoteSettings` (reply timeout, back-off, limits), `parse_vla_url` (the `--vla` forms), `RemoteService`
(a callable `service(Observation) -> dict` that sends the loop's `paco_jax.observation.Observation` to a
`hardware.proposal_server` and returns its checked reply), `RefusedReply`, the link's counters and events
(`LinkEvent`), `RemoteAsyncClient` (an `hardware.sources.AsyncClient` that reports the link's counters per
trial and hands its events to the trial recorder), and the `paco robot run --vla` plan and its services
(`vla_plan`, `open_remote_services`). It speaks `hardware.wire` over the synchronous `websockets` client, so
the robot process runs no asyncio and no JAX.

Threads and what may block. The 250 Hz loop only calls `AsyncClient.submit` / `take`, which never wait.
The `AsyncClient` thread calls this service: it encodes, sends and waits for the reply (at most
`reply_timeout_s`). A connector thread owns the connection: it connects, says hello, checks the welcome,
watches the link and reconnects after a loss with exponential back-off (`backoff_initial_s` doubling to
`backoff_max_s`). While there is no link a call raises at once (nothing is delivered: the gate sees
MISSING, the shield latches the last accepted proposal for 0.30 s, then recovers and freezes the stage).

What a call returns, case by case (each counted in `counters()`):

* a proposal reply with our id: its proposal dict (`replies`); `AsyncClient` stamps it with the
  observation's time and the receipt time, so a slow one (over 0.20 s) is delivered and the gate rejects it
  as TIMING;
* no reply within `reply_timeout_s`: raises (`timeouts`), nothing delivered; a reply that comes later
  carries an old id and is dropped (`late_replies_discarded`); `max_consecutive_timeouts` in a row drop the
  link and reconnect;
* garbage, a text frame, wrong fields or a non-finite number: returns a `RefusedReply` (`garbage_replies`,
  `nonfinite_replies`), which `proposal_from_reply` turns into a present proposal with a NaN schedule that
  the gate rejects: it arrived, and it is never a valid proposal;
* a reply larger than `max_reply_bytes`: websockets closes the link (1009) before buffering it
  (`oversized_replies`), nothing delivered, reconnect;
* an error reply from the server (rate limited, refused observation, source failed): raises
  (`error_replies`, and by code), nothing delivered;
* the connection lost mid-call: raises (`disconnects`), nothing delivered, reconnect.

The observation's camera frames (`Observation.frames`, e.g. from `hardware.vision_client`) travel with it.
The task's truth (`Observation.truth`: target port, material, force limit, true port positions) is sent only
when the server's welcome declares its source an oracle (`hardware.wire`); an oracle's observation must
carry it (the loop builds it for an oracle: `LoopContext.privileged`), else the call is `unsendable`.
"""

from __future__ import annotations

import collections
import dataclasses
import math
import threading
import time
import urllib.parse
from typing import Callable, Mapping, NamedTuple, Optional, Sequence

from websockets.exceptions import ConnectionClosed, InvalidHandshake, InvalidStatus
from websockets.protocol import State
from websockets.sync.client import connect

from hardware import wire
from hardware.served_sources import source_for_method
from hardware.sources import AsyncClient
from hardware.wire import ErrorReply, Welcome, WireError, WireLimits
from paco_jax.observation import Observation

URL_FORMS = "ws://HOST:PORT (the address `paco serve proposal` prints)"
COUNTER_NAMES = ("connect_attempts", "connects", "connect_failures", "unauthorised", "reconnect_attempts",
                 "disconnects", "calls", "unavailable", "replies", "timeouts", "late_replies_discarded",
                 "garbage_replies", "nonfinite_replies", "oversized_replies", "error_replies", "rate_limited",
                 "unsendable", "events_dropped")


@dataclasses.dataclass(frozen=True)
class RemoteSettings:
    """Client-side limits. `reply_timeout_s` is how long a call waits: longer than the gate's 0.20 s service
    timeout, so that a slow reply is delivered and rejected as TIMING rather than silently lost."""

    reply_timeout_s: float = 1.0
    connect_timeout_s: float = 2.0
    backoff_initial_s: float = 0.05
    backoff_max_s: float = 2.0
    max_consecutive_timeouts: int = 3
    max_reply_bytes: int = 64 * 1024
    ping_interval_s: Optional[float] = 2.0
    watch_interval_s: float = 0.05
    max_events: int = 1000

    def __post_init__(self):
        for name in ("reply_timeout_s", "connect_timeout_s", "backoff_initial_s", "backoff_max_s", "watch_interval_s"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not (math.isfinite(value) and value > 0):
                raise ValueError(f"RemoteSettings.{name} must be a finite number > 0, got {value!r}")
        if self.backoff_max_s < self.backoff_initial_s:
            raise ValueError("RemoteSettings.backoff_max_s must be >= backoff_initial_s")
        for name, low in (("max_consecutive_timeouts", 1), ("max_reply_bytes", 4096), ("max_events", 1)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < low:
                raise ValueError(f"RemoteSettings.{name} must be an integer >= {low}, got {value!r}")
        if self.ping_interval_s is not None and not (math.isfinite(self.ping_interval_s) and self.ping_interval_s > 0):
            raise ValueError(f"RemoteSettings.ping_interval_s must be > 0 or None, got {self.ping_interval_s!r}")


def parse_vla_url(text: str) -> str:
    """`ws://HOST:PORT` (a trailing / allowed) normalised; raises ValueError naming the accepted form. A
    token or password in the URL is refused: it would show in process lists and logs."""
    parts = urllib.parse.urlsplit(text or "")
    try:
        port = parts.port
    except ValueError:
        raise ValueError(f"--vla {text!r}: the port must be an integer in [1, 65535]; accepted: {URL_FORMS}") from None
    if parts.username is not None or parts.password is not None:
        raise ValueError(f"--vla {text!r}: no credentials in the URL; put the token in a file (--vla-token-file) "
                         f"or ${wire.TOKEN_ENV}")
    if parts.scheme != "ws" or not parts.hostname or port is None or parts.path not in ("", "/") or parts.query \
            or parts.fragment:
        raise ValueError(f"--vla {text!r} is not understood; accepted: {URL_FORMS}")
    host = parts.hostname
    return f"ws://{'[' + host + ']' if ':' in host else host}:{port}"


class RefusedReply:
    """A reply that arrived but is not a proposal (garbage, non-finite). Not a mapping, so
    `hardware.sources.proposal_from_reply` makes it a present proposal with a NaN schedule: rejected."""

    __slots__ = ("reason",)

    def __init__(self, reason: str):
        self.reason = reason

    def __repr__(self) -> str:
        return f"RefusedReply({self.reason!r})"


class LinkDown(ConnectionError):
    """No connection to the proposal server (nothing is delivered for this call)."""


class ReplyTimeout(TimeoutError):
    """No reply within `RemoteSettings.reply_timeout_s`."""


class ServiceRefused(RuntimeError):
    """The server answered this request with an error reply."""

    def __init__(self, code: str, message: str):
        super().__init__(f"{code}: {message}")
        self.code = code


class LinkEvent(NamedTuple):
    time_s: float  # the service's clock (time.monotonic: the real-time loop's clock)
    kind: str
    data: dict


class _Link:
    def __init__(self, connection, welcome: Welcome):
        self.connection, self.welcome = connection, welcome
        self.lost_reason: Optional[str] = None
        self.timeouts_in_row = 0
        self.noted: set = set()


def _closed_reason(error: ConnectionClosed) -> str:
    frame = error.rcvd or error.sent
    if frame is None:
        return "connection lost without a close frame (server gone or network cut)"
    side = "server" if error.rcvd is not None else "client"
    return f"{side} closed the connection: code {frame.code} {frame.reason!r}"


class RemoteService:
    """A remote proposal source (`source` on the server at `url`) as a service. `start()` starts the
    connector thread; `wait_connected(timeout_s)` waits for the first link; `close()` ends it. A call sends
    the observation's sensed fields with its camera frames (`Observation.frames`), its truth only to an
    oracle; `instruction`, if given, is the instruction's text sent with every request."""

    def __init__(self, url: str, source: str, *, token: Optional[bytes] = None, settings: RemoteSettings = RemoteSettings(),
                 instruction: Optional[str] = None,
                 client_name: str = "paco-robot", clock: Callable[[], float] = time.monotonic):
        self.url = parse_vla_url(url)
        self.source = source
        self.settings = settings
        self._token = token
        self._instruction = instruction
        self._client_name, self._clock = client_name, clock
        self._lock = threading.Lock()
        self._call_lock = threading.Lock()  # one call at a time (an old trial's client thread may still be in one)
        self._link: Optional[_Link] = None
        self._lost = threading.Event()
        self._stopping = threading.Event()
        self._connected = threading.Event()
        self._settled = threading.Event()
        self._refusal: Optional[str] = None
        self._counts = {name: 0 for name in COUNTER_NAMES}
        self._codes: collections.Counter = collections.Counter()
        self._events: collections.deque = collections.deque(maxlen=settings.max_events)
        self._last_error: Optional[str] = None
        self._welcome: Optional[Welcome] = None
        self._next_id = 0
        self._thread: Optional[threading.Thread] = None

    # ------------------------------------------------------------------------------------- lifetime

    def start(self) -> "RemoteService":
        if self._thread is not None:
            raise RuntimeError("RemoteService already started")
        self._thread = threading.Thread(target=self._run, name="vla-connector", daemon=True)
        self._thread.start()
        return self

    def wait_connected(self, timeout_s: float) -> bool:
        return self._connected.wait(timeout_s)

    def wait_settled(self, timeout_s: float) -> bool:
        """Wait until the first attempts had an answer that settles it: a link, or a refusal (the hello refused,
        e.g. `unknown_source`, or HTTP 401). False when neither came within `timeout_s` (unreachable)."""
        return self._settled.wait(timeout_s)

    @property
    def refusal(self) -> Optional[str]:
        """The last refusal's code (a `hardware.wire.ERROR_CODES` code of the hello's refusal, or
        "unauthorised" for HTTP 401); None after a link was made or while nothing was refused."""
        with self._lock:
            return self._refusal

    def close(self, timeout_s: float = 2.0) -> None:
        self._stopping.set()
        self._lost.set()  # wakes the connector's watch
        if self._thread is not None:
            self._thread.join(timeout_s)

    def __enter__(self) -> "RemoteService":
        return self if self._thread is not None else self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------------------------- what others read

    @property
    def welcome(self) -> Optional[Welcome]:
        return self._welcome

    @property
    def connected(self) -> bool:
        return self._connected.is_set()

    def counters(self) -> dict:
        with self._lock:
            counts = dict(self._counts)
            counts["error_codes"] = dict(self._codes)
        return counts

    def state(self) -> dict:
        with self._lock:
            return {"connected": self._connected.is_set(), "last_error": self._last_error}

    def drain_events(self) -> list:
        with self._lock:
            events = list(self._events)
            self._events.clear()
        return events

    def describe(self) -> dict:
        """For the trial record's header."""
        welcome = self._welcome
        return {"transport": "remote", "url": self.url, "source": self.source, "protocol": wire.SUBPROTOCOL,
                "oracle": None if welcome is None else welcome.oracle, "token": self._token is not None,
                "reply_timeout_s": self.settings.reply_timeout_s}

    # ------------------------------------------------------------------------------------- bookkeeping

    def _count(self, name: str, amount: int = 1) -> None:
        with self._lock:
            self._counts[name] += amount

    def _event(self, kind: str, **data) -> None:
        with self._lock:
            if len(self._events) == self._events.maxlen:  # nobody drained them: the oldest goes, counted
                self._counts["events_dropped"] += 1
            self._events.append(LinkEvent(float(self._clock()), kind, data))

    def _note_once(self, link: _Link, key: str, kind: str, **data) -> None:
        """An event for the first case of its kind on this link (a flood of them would flood the record)."""
        if key not in link.noted:
            link.noted.add(key)
            self._event(kind, **data)

    def _mark_lost(self, link: _Link, reason: str) -> None:
        """The link is unusable: the first reason is kept; the connector is woken if it is the current link."""
        with self._lock:
            if link.lost_reason is not None:
                return
            link.lost_reason = reason
            self._last_error = reason
            current = link is self._link
        if current:
            self._lost.set()

    # ------------------------------------------------------------------------------------- the connector

    def _run(self) -> None:
        delay = self.settings.backoff_initial_s
        first = True
        while not self._stopping.is_set():
            self._count("connect_attempts")
            if not first:
                self._count("reconnect_attempts")
            first = False
            headers = {"Authorization": f"Bearer {self._token.decode('utf-8')}"} if self._token is not None else None
            try:
                with connect(self.url, subprotocols=[wire.SUBPROTOCOL], compression=None, additional_headers=headers,
                             open_timeout=self.settings.connect_timeout_s, max_size=self.settings.max_reply_bytes,
                             ping_interval=self.settings.ping_interval_s, ping_timeout=self.settings.ping_interval_s,
                             close_timeout=0.5, proxy=None, user_agent_header=f"{self._client_name} (paco-jax)") as connection:
                    link = _Link(connection, self._handshake(connection))
                    delay = self.settings.backoff_initial_s
                    self._hold(link)
            except (OSError, TimeoutError, InvalidHandshake, ConnectionClosed, WireError, _Refused) as failure:
                self._connect_failed(failure)
            if self._stopping.is_set():
                break
            self._stopping.wait(delay)
            delay = min(2.0 * delay, self.settings.backoff_max_s)
        self._connected.clear()

    def _handshake(self, connection) -> Welcome:
        connection.send(wire.encode_hello(wire.Hello(source=self.source, client=self._client_name)))
        try:
            raw = connection.recv(timeout=self.settings.connect_timeout_s)
        except TimeoutError:
            raise _Refused(f"no welcome within {self.settings.connect_timeout_s} s") from None
        welcome = wire.decode_welcome(raw, WireLimits(max_message_bytes=self.settings.max_reply_bytes))
        if isinstance(welcome, ErrorReply):
            raise _Refused(f"server refused the hello: {welcome.code}: {welcome.message}", code=welcome.code)
        if welcome.source != self.source:
            raise _Refused(f"asked for source {self.source!r}, the server welcomed us to {welcome.source!r}")
        return welcome

    def _hold(self, link: _Link) -> None:
        """Publish the link, watch it until it is lost or we stop, then withdraw it."""
        self._lost.clear()  # before publishing: a loss marked from now on is seen
        with self._lock:
            self._link = link
            self._welcome = link.welcome
            self._counts["connects"] += 1
            self._last_error = None
            self._refusal = None
        self._connected.set()
        self._settled.set()
        self._event("vla_connected", url=self.url, source=link.welcome.source, oracle=link.welcome.oracle)
        while not self._stopping.is_set():
            if self._lost.wait(self.settings.watch_interval_s) or link.lost_reason is not None:
                break
            protocol = link.connection.protocol
            if protocol.state is State.CLOSED:  # the peer went away between calls (keepalive or EOF)
                self._mark_lost(link, _closed_reason(protocol.close_exc))
        self._connected.clear()
        with self._lock:
            self._link = None
        if not self._stopping.is_set():
            self._count("disconnects")
            self._event("vla_link_lost", reason=link.lost_reason or "lost")

    def _connect_failed(self, failure: BaseException) -> None:
        refusal = None
        if isinstance(failure, InvalidStatus):
            status = failure.response.status_code
            text = f"HTTP {status} from the server" + (": wrong or missing token" if status == 401 else "")
            if status == 401:
                self._count("unauthorised")
                refusal = "unauthorised"
        else:
            text = f"{type(failure).__name__}: {failure}"
            refusal = failure.code if isinstance(failure, _Refused) else None
        self._count("connect_failures")
        with self._lock:
            changed = text != self._last_error
            self._last_error = text
            if refusal is not None:
                self._refusal = refusal
        if refusal is not None:
            self._settled.set()
        if changed:
            self._event("vla_connect_failed", url=self.url, error=text)

    # ------------------------------------------------------------------------------------- a call

    def __call__(self, observation: Observation):
        with self._call_lock:
            return self._call(observation)

    def _call(self, observation: Observation):
        self._count("calls")
        with self._lock:
            link = self._link
            last_error = self._last_error
        if link is None or link.lost_reason is not None:
            self._count("unavailable")
            raise LinkDown(f"no connection to {self.url} ({last_error or 'connecting'})")
        self._next_id += 1
        request_id = self._next_id
        welcome = link.welcome
        limits = WireLimits(max_message_bytes=welcome.max_message_bytes, max_frames=max(1, welcome.max_frames),
                            max_frame_side=welcome.max_frame_side)
        try:
            data = wire.encode_observation(request_id, observation, oracle=welcome.oracle, limits=limits,
                                           instruction=self._instruction)
        except WireError as error:  # nothing is sent, nothing delivered; the record says why, once per link
            self._count("unsendable")
            self._note_once(link, f"unsendable:{error.code}", "vla_request_unsendable", code=error.code,
                            field=error.field, message=str(error))
            raise
        try:
            link.connection.send(data)
        except ConnectionClosed as closed:
            self._mark_lost(link, _closed_reason(closed))
            raise LinkDown(link.lost_reason) from None
        return self._await_reply(link, request_id)

    def _await_reply(self, link: _Link, request_id: int):
        settings = self.settings
        reply_limits = WireLimits(max_message_bytes=settings.max_reply_bytes)
        deadline = self._clock() + settings.reply_timeout_s
        while True:
            remaining = deadline - self._clock()
            if remaining <= 0:
                self._count("timeouts")
                link.timeouts_in_row += 1
                self._note_once(link, "timeout", "vla_reply_timeout", timeout_s=settings.reply_timeout_s)
                if link.timeouts_in_row >= settings.max_consecutive_timeouts:
                    self._mark_lost(link, f"{link.timeouts_in_row} replies in a row later than {settings.reply_timeout_s} s")
                raise ReplyTimeout(f"no reply from {self.url} within {settings.reply_timeout_s} s")
            try:
                raw = link.connection.recv(timeout=remaining)
            except TimeoutError:
                continue
            except ConnectionClosed as closed:
                if closed.sent is not None and closed.sent.code == 1009:
                    self._count("oversized_replies")
                    self._note_once(link, "oversized", "vla_reply_rejected", code="oversized",
                                    message=f"reply over {settings.max_reply_bytes} bytes")
                self._mark_lost(link, _closed_reason(closed))
                raise LinkDown(link.lost_reason) from None
            try:
                reply = wire.decode_reply(raw, reply_limits)
            except WireError as error:
                self._count("nonfinite_replies" if error.code == "nonfinite" else "garbage_replies")
                self._note_once(link, f"bad:{error.code}", "vla_reply_rejected", code=error.code, message=str(error))
                link.timeouts_in_row = 0
                return RefusedReply(f"{error.code}: {error}")
            if reply.request_id is not None and reply.request_id < request_id:
                self._count("late_replies_discarded")
                continue
            if reply.request_id is not None and reply.request_id > request_id:
                self._count("garbage_replies")
                return RefusedReply(f"reply to request {reply.request_id}, which was never sent")
            link.timeouts_in_row = 0
            if isinstance(reply, ErrorReply):
                with self._lock:
                    self._counts["error_replies"] += 1
                    self._counts["rate_limited"] += reply.code == "rate_limited"
                    self._codes[reply.code] += 1
                self._note_once(link, f"error:{reply.code}", "vla_reply_refused", code=reply.code,
                                field=reply.field, message=reply.message)
                raise ServiceRefused(reply.code, reply.message)
            self._count("replies")
            return reply.proposal


class _Refused(Exception):
    """The server answered the hello with a refusal (`code`: its error code), or with something else than
    asked for (`code` None)."""

    def __init__(self, message: str, code: Optional[str] = None):
        super().__init__(message)
        self.code = code


def counters_since(now: Mapping, before: Mapping) -> dict:
    """`RemoteService.counters()` differences (the nested error codes too)."""
    delta = {name: int(now.get(name, 0)) - int(before.get(name, 0)) for name in COUNTER_NAMES}
    codes_now, codes_before = now.get("error_codes", {}), before.get("error_codes", {})
    delta["error_codes"] = {code: n - codes_before.get(code, 0) for code, n in codes_now.items()
                            if n - codes_before.get(code, 0)}
    return delta


class RemoteAsyncClient(AsyncClient):
    """`AsyncClient` around a `RemoteService` that outlives it (one link for many trials): `counters()` adds
    the link's counters since `start()` (`link`) and its state (`link_state`), `drain_events()` hands the
    link's events to `hardware.loop.run_trial` for the trial record."""

    def __init__(self, remote: RemoteService, **options):
        super().__init__(remote, **options)
        self.remote = remote
        self._baseline = remote.counters()

    def start(self) -> None:
        self._baseline = self.remote.counters()
        super().start()

    def counters(self) -> dict:
        return {**super().counters(), "link": counters_since(self.remote.counters(), self._baseline),
                "link_state": self.remote.state(), "service": self.remote.describe()}

    def drain_events(self) -> list:
        return self.remote.drain_events()


def open_remote_services(url: str, sources: Mapping[str, str], *, token: Optional[bytes] = None,
                         settings: RemoteSettings = RemoteSettings(), timeout_s: float = 5.0,
                         optional: Sequence[str] = ()) -> dict:
    """One started, connected `RemoteService` per key of `sources` (method name -> source name). A key in
    `optional` whose source the server says it does not serve (`unknown_source`) is left out of the result
    (the caller runs it in-process and says so); any other key that does not connect within `timeout_s`
    raises ValueError naming the URL, the source and the last error (the ones opened are closed again)."""
    opened = {}
    try:
        for key, source in sources.items():
            remote = RemoteService(url, source, token=token, settings=settings).start()
            opened[key] = remote
            remote.wait_settled(timeout_s)
            if remote.connected:
                continue
            if key in optional and remote.refusal == "unknown_source":
                opened.pop(key).close()
                continue
            when = "" if remote.refusal is not None else f" within {timeout_s} s"
            raise ValueError(f"--vla {url}: no connection for source {source!r}{when}: "
                             f"{remote.state()['last_error'] or 'no answer'}")
    except BaseException:
        for remote in opened.values():
            remote.close()
        raise
    return opened


class VlaPlan(NamedTuple):
    url: str  # normalised ws://HOST:PORT
    sources: tuple  # ((method, source), ...)
    token: Optional[bytes]
    required: tuple  # the methods that must be served (named on the command line); the rest may run in-process


def vla_plan(url: Optional[str], methods, source: Optional[str], token_file, pace: str, *,
             named: Optional[Sequence[str]] = None) -> VlaPlan:
    """`paco robot run --vla` checked. Raises ValueError naming the option. The source of a method is
    `--vla-source` (one method only) or the registered source that serves it
    (`hardware.served_sources.source_for_method`). `named`: the methods named on the command line (default:
    all of `methods`); the others came from `--method all`, and one the server does not serve runs
    in-process."""
    if url is None:
        raise ValueError("--vla-source and --vla-token-file go with --vla ws://HOST:PORT")
    url = parse_vla_url(url)
    if pace != "realtime":
        raise ValueError("--vla needs real-time pacing: lock-step (--fast) runs on simulated time, which cannot time "
                         "a network service; use --realtime with --direct, or the drivers (the default)")
    if source is not None and len(methods) != 1:
        raise ValueError(f"--vla-source goes with exactly one --method (got {', '.join(methods)})")
    try:
        pairs = tuple((name, source or source_for_method(name)) for name in methods)
    except ValueError as error:
        raise ValueError(f"--vla: {error}") from None
    token = wire.read_token(token_file, what="--vla-token-file")
    host = urllib.parse.urlsplit(url).hostname
    if token is None and not wire.is_loopback_host(host):
        raise ValueError(f"--vla {url} is not on this machine, so its server requires a token: --vla-token-file PATH "
                         f"or ${wire.TOKEN_ENV}")
    required = tuple(methods) if named is None or source is not None else tuple(m for m in methods if m in named)
    return VlaPlan(url, pairs, token, required)
