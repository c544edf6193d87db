"""The proposal service on loopback: the server's limits and refusals, and the robot-side client against real
and scripted servers (late, garbage, oversized, NaN, lost, restarted, unauthorised). Everything binds
127.0.0.1 (one test binds a non-loopback address inside its own network namespace, where nothing else can
reach it). Waits are on events or on a condition with a deadline, never a bare sleep that races."""

from __future__ import annotations

import asyncio
import json
import math
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
from websockets.asyncio.server import serve
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from hardware import serve_cli, wire
from hardware.proposal_server import ProposalServer, ServerSettings, ServerThread
from hardware.remote_service import (LinkDown, RefusedReply, RemoteAsyncClient, RemoteService, RemoteSettings,
                                     ReplyTimeout, ServiceRefused, open_remote_services, vla_plan)
from hardware.served_sources import ServedSource, load_source, per_request, source_for_method
from hardware.shield_np import gate, shield_init
from hardware.sources import (AsyncClient, energy_tank_service, nonsemantic_service, oracle_service,
                              proposal_from_reply)
from hardware.vision_client import VisionClient
from paco_jax.config import GateReason, ShieldConfig
from paco_jax.observation import Observation, TaskTruth
from paco_jax.types import Schedule, ShieldInput
from tests.camera_builders import ClockedCamera

ROOT = Path(__file__).resolve().parents[1]
TOKEN = b"loopback-test-token-0123456789"
FAST = RemoteSettings(reply_timeout_s=1.0, backoff_initial_s=0.02, backoff_max_s=0.2, watch_interval_s=0.01)


CONFIG = ShieldConfig()
PORTS = np.array([[0.0, 0.0, 0.0], [0.02, 0.0, 0.0]])
TRUTH = TaskTruth(target_port=np.int32(1), material=np.int32(1), force_limit_n=np.float64(8.0),
                  port_positions=PORTS[1:])


def observation(time_s=1.0, x=0.001, truth=TRUTH) -> Observation:
    """An observation as the robot loop builds it for an oracle method (numpy values, the truth attached)."""
    return Observation(
        time_s=np.float64(time_s), dt_s=np.float64(0.004), wrench=np.array([1.0, 2.0, 3.0, 0, 0, 0]),
        wrench_stamp_s=np.float64(time_s), pose=np.array([x, 0.0, 0.01, 0.0, 0.0, 0.0]),
        reference=np.array([x, 0.0, 0.012, 0.0, 0.0, 0.0]), port_position=np.zeros(6), port_velocity=np.zeros(6),
        theta=Schedule(np.ones(6), np.full(6, 50.0), np.full(6, 500.0)), stage=np.int32(0), binding=np.int32(0),
        goal_reached=True, depth_estimate=-0.01, governor_mode=np.int32(0), tank_energy=np.float64(10.0),
        believed_ports=PORTS, port_present=np.ones(len(PORTS), bool), program_target=np.int32(-1), context_id=np.int32(0), truth=truth)


def served(name):
    """A registered source, built for the loop's default shield config (as `paco serve proposal` does)."""
    return load_source(name, config=CONFIG)


def wait_for(predicate, timeout_s=5.0, what="condition"):
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(0.005)


def gate_reasons(proposal, now) -> int:
    config = ShieldConfig()
    inputs = ShieldInput(proposal=proposal, wrench=np.zeros(6), wrench_stamp_s=np.float64(now), position=np.zeros(6),
                         velocity=np.zeros(6), state_stamp_s=np.float64(now), time_s=np.float64(now),
                         dt_s=np.float64(0.004), context_id=np.int32(0), num_bindings=np.int32(2))
    result = gate(config, shield_init(config), inputs)
    return -1 if bool(result.accepted) else int(result.reasons)


class CountingSource:
    """A served source that counts its calls (and can block them on an event)."""

    def __init__(self, name="counting", oracle=False, service=nonsemantic_service, batched=False):
        self.calls, self.batches, self.requests = 0, [], []
        self.lock = threading.Lock()
        self.release = threading.Event()
        self.release.set()
        self.service, self.oracle = service, oracle
        self.served = ServedSource(name=name, oracle=oracle, propose_batch=self.propose_batch, batched=batched)

    def propose_batch(self, requests):
        self.release.wait(5.0)
        with self.lock:
            self.calls += len(requests)
            self.batches.append(len(requests))
            self.requests.extend(requests)
        return [self.service(r.observation) for r in requests]


def server(*sources, **settings) -> ServerThread:
    return ServerThread(ProposalServer(list(sources), ServerSettings(port=0, **settings))).start()


class ScriptedServer:
    """A WebSocket server that says the welcome it is told and answers each observation with
    `script(index, message) -> [(delay_s, frame), ...]` (frames sent as they are: bytes, text or garbage)."""

    def __init__(self, script, *, oracle=False, source="nonsemantic"):
        self.script, self.oracle, self.source = script, oracle, source
        self.received: list = []
        self._ready = threading.Event()
        self._thread = threading.Thread(target=lambda: asyncio.run(self._main()), daemon=True)

    async def _main(self):
        self._stop = asyncio.Event()
        self._loop = asyncio.get_running_loop()
        async with serve(self._handle, "127.0.0.1", 0, subprotocols=[wire.SUBPROTOCOL], max_size=None) as srv:
            self.port = srv.sockets[0].getsockname()[1]
            self._ready.set()
            await self._stop.wait()

    async def _handle(self, connection):
        hello = wire.decode_hello(await connection.recv())
        await connection.send(wire.encode_welcome(wire.Welcome(hello.source, self.oracle, 1 << 20, 1e4, 100, 4, 512)))
        index = 0
        async for message in connection:
            self.received.append(message)
            for delay, frame in self.script(index, msgpack.unpackb(message)):
                await asyncio.sleep(delay)
                await connection.send(frame)
            index += 1

    @property
    def url(self):
        return f"ws://127.0.0.1:{self.port}"

    def __enter__(self):
        self._thread.start()
        assert self._ready.wait(5.0)
        return self

    def __exit__(self, *exc):
        self._loop.call_soon_threadsafe(self._stop.set)
        self._thread.join(5.0)


def proposal_frame(message, **changes) -> bytes:
    reply = {**oracle_service(observation()), **changes}
    return msgpack.packb({"type": "proposal", "id": message["id"], "proposal": reply}, use_bin_type=True)


def remote(url, source="nonsemantic", settings=FAST, **options) -> RemoteService:
    service = RemoteService(url, source, settings=settings, **options).start()
    assert service.wait_connected(5.0), service.state()
    return service


# ------------------------------------------------------------------------------------------- the real server

@pytest.mark.parametrize("name, service", [("oracle", oracle_service), ("nonsemantic", nonsemantic_service),
                                           ("energy-tank", energy_tank_service(CONFIG))])
def test_a_served_source_answers_as_the_in_process_service_does(name, service):
    with server(served(name)) as thread, remote(thread.url, name) as link:
        assert link.welcome.oracle == (name == "oracle")  # energy-tank binds the workcell's port: no oracle
        for x in (0.0, 0.015, 0.03):
            expected = {**service(observation(x=x))}
            expected.update({k: tuple(expected[k]) for k in ("mass", "damping", "stiffness")})
            assert link(observation(x=x)) == expected
        assert link.counters()["replies"] == 3


def test_a_non_oracle_source_never_receives_the_privileged_truth_and_an_oracle_does():
    plain, oracle = CountingSource("plain", oracle=False), CountingSource("truth", oracle=True, service=oracle_service)
    with server(plain.served, oracle.served) as thread:
        with remote(thread.url, "plain") as a, remote(thread.url, "truth") as b:
            a(observation())  # the observation holds the truth; the client does not send it to a non-oracle
            assert b(observation())["binding"] == 1  # the oracle bound the instructed port
    assert plain.requests[0].observation.truth is None
    truth = oracle.requests[0].observation.truth
    assert (int(truth.target_port), int(truth.material), float(truth.force_limit_n)) == (1, 1, 8.0)
    np.testing.assert_array_equal(truth.port_positions, TRUTH.port_positions)
    with ScriptedServer(lambda i, m: [(0, proposal_frame(m))], oracle=False) as fake, remote(fake.url) as link:
        link(observation())
    with ScriptedServer(lambda i, m: [(0, proposal_frame(m))], oracle=True) as fake_oracle, \
            remote(fake_oracle.url) as link:
        link(observation())
    assert "truth" not in msgpack.unpackb(fake.received[0])  # never on the wire to a non-oracle
    assert msgpack.unpackb(fake_oracle.received[0])["truth"]["target_port"] == 1


def test_an_oracle_without_the_truth_is_asked_nothing_and_the_record_says_why():
    source = CountingSource("truth", oracle=True, service=oracle_service)
    with server(source.served) as thread, remote(thread.url, "truth") as link:
        with pytest.raises(wire.WireError, match="field 'truth' is missing"):
            link(observation(truth=None))  # a loop that built no truth (a non-privileged context)
        counts = link.counters()
        kinds = [event.kind for event in link.drain_events()]
    assert source.calls == 0 and counts["unsendable"] == 1 and "vla_request_unsendable" in kinds


def _raw_session(url, source="counting", token=None):
    headers = {"Authorization": f"Bearer {token.decode()}"} if token else None
    connection = connect(url, subprotocols=[wire.SUBPROTOCOL], compression=None, additional_headers=headers,
                         proxy=None, open_timeout=5, close_timeout=1, legacy=True)
    connection.send(wire.encode_hello(wire.Hello(source, "test")))
    welcome = wire.decode_welcome(connection.recv(timeout=5))
    assert isinstance(welcome, wire.Welcome), welcome
    return connection


def _observe(**sensed_changes) -> dict:
    message = msgpack.unpackb(wire.encode_observation(5, observation(), oracle=False))
    message["sensed"].update(sensed_changes)
    return message


BAD_MESSAGES = [
    (b"\x93\x01", "malformed", "truncated"),
    ("a text frame", "malformed", "text frame"),
    (msgpack.packb({**_observe(pose=[0.0, math.nan, 0.0, 0.0, 0.0, 0.0])}), "nonfinite", "sensed.pose[1]"),
    (msgpack.packb({**_observe(believed_ports=[[0.0] * 3] * 17)}), "oversized", "1 to 16 rows"),
    (msgpack.packb({**_observe(), "truth": {"target_port": 0, "material": 0, "force_limit_n": 1.0,
                                            "port_positions": [[0.0, 0.0, 0.0]]}}), "privileged", "not an oracle"),
    (msgpack.packb({**_observe(), "type": "hello"}), "protocol", "'observe'"),
]


def test_bad_messages_get_an_error_reply_naming_the_field_and_never_reach_the_source():
    source = CountingSource()
    with server(source.served) as thread:
        connection = _raw_session(thread.url)
        for message, code, text in BAD_MESSAGES:
            connection.send(message)
            reply = wire.decode_reply(connection.recv(timeout=5))
            assert isinstance(reply, wire.ErrorReply) and reply.code == code and text in reply.message, reply
        assert source.calls == 0  # nothing reached it
        connection.send(msgpack.packb(_observe()))  # the session is still open, and a good message is answered
        assert isinstance(wire.decode_reply(connection.recv(timeout=5)), wire.ProposalReply)
        assert source.calls == 1
        connection.close()
        assert thread.stats()["stats"]["refused_nonfinite"] == 1


def test_a_frame_over_the_message_limit_closes_the_connection_before_the_source_is_called():
    source = CountingSource()
    with server(source.served, limits=wire.WireLimits(max_message_bytes=8192)) as thread:
        connection = _raw_session(thread.url)
        connection.send(b"\x00" * 9000)
        with pytest.raises(ConnectionClosed) as closed:
            connection.recv(timeout=5)
        assert closed.value.rcvd.code == 1009 and "8192" in closed.value.rcvd.reason
        assert source.calls == 0
        wait_for(lambda: thread.stats()["stats"].get("refused_oversized_frame") == 1, what="the server's count")


def test_a_source_that_raises_or_answers_nan_gets_an_error_reply_and_the_client_delivers_nothing():
    def broken(observation):
        raise RuntimeError("model crashed")

    def nan_schedule(observation):
        return {**nonsemantic_service(observation), "damping": (math.nan,) * 6}

    with server(per_request("broken", False, broken), per_request("nan", False, nan_schedule)) as thread:
        with remote(thread.url, "broken") as a, remote(thread.url, "nan") as b:
            with pytest.raises(ServiceRefused, match="source_failed: .*RuntimeError: model crashed"):
                a(observation())
            with pytest.raises(ServiceRefused, match=r"nonfinite: field proposal.damping\[0\] must be finite"):
                b(observation())
            client = AsyncClient(b, source_id=10, context_id=0, period_s=0.005)
            client.start()
            try:
                for count in (1, 2, 3):
                    client.submit(observation(time.monotonic()))
                    wait_for(lambda n=count: client.counters()["errors"] >= n, what="a refused call")
                assert not bool(client.take(time.monotonic()).present)  # nothing delivered: the gate sees MISSING
            finally:
                client.stop()
            assert b.counters()["error_replies"] >= 3 and b.counters()["error_codes"]["nonfinite"] >= 3


def test_a_client_flood_is_bounded_by_the_rate_limit_and_another_client_is_still_served():
    source = CountingSource()
    rate, burst = 50.0, 5
    with server(source.served, max_requests_per_s=rate, burst=burst, max_consecutive_refusals=20) as thread:
        with remote(thread.url, "counting") as polite:
            flood = _raw_session(thread.url)
            message = msgpack.packb(_observe())
            started = time.monotonic()
            sent = 0
            try:
                for _ in range(300):  # within the socket buffers: the flood never waits on the server
                    flood.send(message)
                    sent += 1
            except ConnectionClosed:
                pass
            codes, closed = [], None
            while closed is None:
                try:
                    reply = wire.decode_reply(flood.recv(timeout=5))
                    codes.append(reply.code if isinstance(reply, wire.ErrorReply) else "proposal")
                except ConnectionClosed as error:
                    closed = error
            elapsed = time.monotonic() - started
            assert polite(observation()) is not None  # its own bucket: served during and after the flood
        assert closed.rcvd.code == 1008 and "rate limit" in closed.rcvd.reason
        assert codes[-19:] == ["rate_limited"] * 19  # 20 refusals in a row: 19 answered, the 20th closes
        served = codes.count("proposal")
        assert served <= burst + rate * elapsed + 1  # the bucket's bound
        assert source.calls == served + 1  # + the polite call: nothing refused reached the source
        assert thread.stats()["stats"]["closed_rate"] == 1


def test_concurrent_requests_queued_while_the_source_is_busy_go_in_one_batched_call():
    source = CountingSource(batched=True)
    source.release.clear()  # the first batch blocks until every other request has queued
    clients = 4
    with server(source.served) as thread:
        links = [remote(thread.url, "counting") for _ in range(clients)]
        replies = [None] * clients

        def ask(index):
            replies[index] = links[index](observation(x=0.02 * (index % 2)))

        threads = [threading.Thread(target=ask, args=(i,)) for i in range(clients)]
        threads[0].start()
        wait_for(lambda: thread.stats()["stats"].get("requests", 0) == 1, what="the first request")
        for t in threads[1:]:
            t.start()
        wait_for(lambda: thread.stats()["stats"].get("requests", 0) == clients, what="every request queued")
        source.release.set()
        for t in threads:
            t.join(5.0)
        for link in links:
            link.close()
        assert thread.stats()["batch_sizes"]["counting"] == {1: 1, clients - 1: 1}
    assert source.batches == [1, clients - 1]
    assert [reply["binding"] for reply in replies] == [0, 1, 0, 1]  # each client got its own answer


def test_with_a_batch_window_requests_arriving_together_at_an_idle_source_go_in_one_call():
    source = CountingSource(batched=True)
    clients = 3
    with server(source.served, batch_window_s=0.5) as thread:
        links = [remote(thread.url, "counting") for _ in range(clients)]
        start = threading.Barrier(clients)
        replies = [None] * clients

        def ask(index):
            start.wait(5.0)
            replies[index] = links[index](observation(x=0.02 * (index % 2)))

        threads = [threading.Thread(target=ask, args=(i,)) for i in range(clients)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(5.0)
        for link in links:
            link.close()
    assert source.batches == [clients] and [reply["binding"] for reply in replies] == [0, 1, 0]


def test_connections_over_the_limit_and_clients_without_a_hello_are_closed():
    source = CountingSource()
    with server(source.served, max_connections=1, hello_timeout_s=0.2) as thread:
        with remote(thread.url, "counting"):
            extra = RemoteService(thread.url, "counting", settings=FAST).start()
            wait_for(lambda: extra.counters()["connect_failures"] >= 1, what="the refusal")
            assert not extra.connected and "1013" in extra.state()["last_error"]
            extra.close()
        silent = connect(thread.url, subprotocols=[wire.SUBPROTOCOL], proxy=None, legacy=True)
        with pytest.raises(ConnectionClosed) as closed:
            silent.recv(timeout=5)
        assert closed.value.rcvd.code == 1008 and "no hello" in closed.value.rcvd.reason


def test_a_method_the_server_does_not_serve_is_left_to_run_in_process_only_where_it_is_optional():
    with server(served("nonsemantic")) as thread:
        started = time.monotonic()
        opened = open_remote_services(thread.url, {"oracle": "oracle", "nonsemantic": "nonsemantic"},
                                      settings=FAST, timeout_s=5.0, optional=["oracle"])
        try:
            assert list(opened) == ["nonsemantic"] and opened["nonsemantic"].connected
        finally:
            for link in opened.values():
                link.close()
        assert time.monotonic() - started < 4.0  # the refusal settles it: no waiting for the timeout
        with pytest.raises(ValueError, match="no connection for source 'oracle'.*unknown_source.*nonsemantic"):
            open_remote_services(thread.url, {"oracle": "oracle"}, settings=FAST, timeout_s=5.0)


def test_an_unknown_source_is_refused_naming_the_ones_served():
    with server(served("nonsemantic")) as thread:
        link = RemoteService(thread.url, "vla", settings=FAST).start()
        wait_for(lambda: link.counters()["connect_failures"] >= 1, what="the refusal")
        assert "unknown_source" in link.state()["last_error"] and "nonsemantic" in link.state()["last_error"]
        link.close()


def test_through_the_vision_client_the_camera_frames_reach_the_source_and_the_link_events_the_record():
    source = CountingSource()
    now = [10.0]
    camera = ClockedCamera(lambda: now[0], role="wrist", t0=10.0)
    with server(source.served) as thread, remote(thread.url, "counting") as link:
        client = VisionClient(RemoteAsyncClient(link, source_id=11, context_id=0), {"wrist": camera})
        client.start()
        try:
            now[0] = 10.05  # frame 1 (captured at 10.033 s) has arrived, 17 ms old
            client.submit(observation(now[0], truth=None))
            wait_for(lambda: client.counters()["replies"] == 1, what="the reply")
            proposal = client.take(now[0])
        finally:
            client.stop()
        kinds = [event.kind for event in client.drain_events()]
    asked = source.requests[0].observation
    shown = camera.delivered[-1]
    assert set(asked.frames) == {"wrist"} and asked.frames["wrist"].shape == shown.color.shape
    np.testing.assert_array_equal(asked.frames["wrist"], shown.color)  # the colour image, as captured
    assert float(asked.time_s) == shown.stamp_s == float(asked.frames_time_s) and float(asked.loop_time_s) == 10.05
    assert bool(proposal.present) and float(proposal.issued_s) == shown.stamp_s  # issued when the scene was seen
    assert kinds == ["vla_connected"]


# ------------------------------------------------------------------------------------------- the token

def test_a_token_bind_refuses_a_missing_or_wrong_token_before_any_session():
    source = CountingSource()
    with server(source.served, token=TOKEN, require_token=True) as thread:
        for token in (None, b"wrong-token-but-long-enough-000"):
            link = RemoteService(thread.url, "counting", token=token, settings=FAST).start()
            wait_for(lambda: link.counters()["unauthorised"] >= 1, what="the 401")
            assert not link.connected and "HTTP 401" in link.state()["last_error"]
            with pytest.raises(LinkDown):
                link(observation())
            link.close()
        assert source.calls == 0
        assert thread.stats()["stats"]["refused_unauthorised"] >= 2
        with remote(thread.url, "counting", token=TOKEN) as link:
            assert link(observation())["binding"] == 0


def test_a_non_loopback_bind_without_a_token_is_refused_before_binding(tmp_path, capsys):
    for host in ("0.0.0.0", "::", "10.1.2.3"):
        with pytest.raises(ValueError, match="needs a shared-secret token"):
            ServerSettings(host=host)
    with pytest.raises(ValueError, match="require_token is set"):
        ServerSettings(require_token=True)
    with pytest.raises(SystemExit):
        serve_cli.main(["proposal", "--host", "0.0.0.0", "--port", "0"], environ={})
    assert "needs a shared-secret token" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        serve_cli.main(["proposal", "--token", "x"])  # there is no such option: never on the command line
    assert "unrecognized arguments: --token" in capsys.readouterr().err


NAMESPACE_PROBE = textwrap.dedent("""
    import json, sys, time
    sys.path.insert(0, sys.argv[1])
    from hardware.proposal_server import ProposalServer, ServerSettings, ServerThread
    from hardware.remote_service import RemoteService, RemoteSettings
    from tests.test_proposal_service import observation, served, TOKEN, FAST
    out = {}
    try:
        ServerSettings(host="10.77.0.1", port=0)
    except ValueError as error:
        out["no_token"] = str(error)
    thread = ServerThread(ProposalServer([served("nonsemantic")], ServerSettings(host="10.77.0.1", port=0,
                                                                                     token=TOKEN))).start()
    for name, token in (("missing", None), ("wrong", b"not-the-token-0123456789"), ("right", TOKEN)):
        link = RemoteService(thread.url, "nonsemantic", token=token, settings=FAST).start()
        deadline = time.monotonic() + 5
        while not link.connected and link.counters()["unauthorised"] == 0 and time.monotonic() < deadline:
            time.sleep(0.01)
        out[name] = {"connected": link.connected, "unauthorised": link.counters()["unauthorised"],
                     "reply": link(observation())["binding"] if link.connected else None}
        link.close()
    out["url"] = thread.url
    thread.stop()
    print(json.dumps(out))
""")


def test_a_non_loopback_bind_in_a_private_network_namespace_needs_the_token():
    """10.77.0.1 is not a loopback address, so the server applies the non-loopback rule; it exists only inside
    an unprivileged user + network namespace (`unshare -rn`), which no other host can reach."""
    setup = "ip link set lo up && ip addr add 10.77.0.1/32 dev lo"
    try:
        probe = subprocess.run(["unshare", "-rn", "sh", "-c", f"{setup} && echo ok"], capture_output=True, text=True,
                               timeout=20)
    except (FileNotFoundError, subprocess.TimeoutExpired):
        pytest.skip("unshare is not available")
    if probe.stdout.strip() != "ok":
        pytest.skip(f"no unprivileged network namespace here: {probe.stderr.strip()}")
    result = subprocess.run(["unshare", "-rn", "sh", "-c", f'{setup} && exec "$0" -c "$1" "$2"', sys.executable,
                             NAMESPACE_PROBE, str(ROOT)], capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert result.returncode == 0, result.stderr
    out = json.loads(result.stdout.strip().splitlines()[-1])
    assert "needs a shared-secret token" in out["no_token"] and out["url"].startswith("ws://10.77.0.1:")
    assert out["missing"] == {"connected": False, "unauthorised": out["missing"]["unauthorised"], "reply": None}
    assert out["missing"]["unauthorised"] >= 1 and out["wrong"]["unauthorised"] >= 1 and not out["wrong"]["connected"]
    assert out["right"] == {"connected": True, "unauthorised": 0, "reply": 0}


# ------------------------------------------------------------------------------------------- the client

def test_a_slow_reply_is_delivered_stamped_and_the_gate_rejects_it_as_timing():
    with ScriptedServer(lambda i, m: [(0.25, proposal_frame(m))]) as fake, remote(fake.url) as link:
        client = AsyncClient(link, source_id=10, context_id=0)
        client.start()
        try:
            issued = time.monotonic()
            client.submit(observation(issued))
            assert not bool(client.take(time.monotonic()).present)  # take never waits for the network
            wait_for(lambda: client.counters()["replies"] == 1, what="the slow reply")
            proposal = client.take(time.monotonic())
        finally:
            client.stop()
    assert bool(proposal.present) and float(proposal.received_s) - issued >= 0.25
    assert gate_reasons(proposal, float(proposal.received_s)) & int(GateReason.TIMING)
    assert link.counters()["replies"] == 1 and link.counters()["timeouts"] == 0


def test_a_reply_past_the_reply_timeout_is_counted_and_dropped_when_it_arrives():
    held = []

    def script(index, message):  # the first reply is held back until the second request has arrived
        if index == 0:
            held.append(message)
            return []
        return [(0, proposal_frame(held[0])), (0, proposal_frame(message))]

    settings = RemoteSettings(reply_timeout_s=0.3, backoff_initial_s=0.02, watch_interval_s=0.01)
    with ScriptedServer(script) as fake, remote(fake.url, settings=settings) as link:
        with pytest.raises(ReplyTimeout):
            link(observation())
        assert link(observation())["binding"] == 1  # the late reply to the first request was passed over
        counts = link.counters()
    assert (counts["timeouts"], counts["late_replies_discarded"], counts["replies"]) == (1, 1, 1)
    assert counts["disconnects"] == 0


def test_replies_that_never_come_drop_the_link_after_the_timeout_limit_and_it_is_reopened():
    settings = RemoteSettings(reply_timeout_s=0.1, max_consecutive_timeouts=2, backoff_initial_s=0.02,
                              watch_interval_s=0.01)
    with ScriptedServer(lambda i, m: []) as fake, remote(fake.url, settings=settings) as link:
        for _ in range(2):
            with pytest.raises(ReplyTimeout):
                link(observation())
        wait_for(lambda: link.counters()["connects"] == 2, what="the new link")
        counts = link.counters()
        lost = [event.data["reason"] for event in link.drain_events() if event.kind == "vla_link_lost"]
    assert counts["timeouts"] == 2 and counts["disconnects"] == 1
    assert lost == ["2 replies in a row later than 0.1 s"]


BAD_REPLIES = [
    lambda m: b"\xc1garbage",
    lambda m: "a text frame",
    lambda m: proposal_frame(m)[:-3],
    lambda m: proposal_frame(m, damping=[math.nan] * 6),
    lambda m: proposal_frame(m, stiffness=[math.inf, 1, 1, 1, 1, 1]),
    lambda m: proposal_frame(m, mass=[1.0] * 5),
    lambda m: proposal_frame(m, stage=1.5),
    lambda m: proposal_frame(m, target_offset=[0.0, math.nan, 0.0]),
    lambda m: msgpack.packb({"type": "proposal", "id": m["id"] + 7, "proposal": oracle_service(observation())}),
]


def test_garbage_text_truncated_and_nonfinite_replies_never_become_valid_proposals():
    with ScriptedServer(lambda i, m: [(0, BAD_REPLIES[i](m))]) as fake, remote(fake.url) as link:
        for _ in BAD_REPLIES:
            reply = link(observation())
            assert isinstance(reply, RefusedReply), reply
            proposal = proposal_from_reply(reply, issued_s=1.0, received_s=1.001, source_id=10, context_id=0)
            assert bool(proposal.present) and gate_reasons(proposal, 1.002) & int(GateReason.NONFINITE)
        assert link.connected  # a bad reply does not drop the link
        counts = link.counters()
        kinds = [e.data["code"] for e in link.drain_events() if e.kind == "vla_reply_rejected"]
    assert counts["nonfinite_replies"] == 3 and counts["garbage_replies"] == len(BAD_REPLIES) - 3
    assert counts["replies"] == 0 and sorted(set(kinds)) == ["malformed", "nonfinite"]


def test_an_oversized_reply_closes_the_link_delivers_nothing_and_the_client_reconnects():
    huge = msgpack.packb({"type": "proposal", "id": 1, "proposal": {}, "pad": bytes(100_000)})
    answered = []

    def script(index, message):  # the first reply of all (on any connection) is too large
        answered.append(message)
        return [(0, huge if len(answered) == 1 else proposal_frame(message))]

    with ScriptedServer(script) as fake, remote(fake.url) as link:
        with pytest.raises(LinkDown, match="1009"):
            link(observation())
        wait_for(lambda: link.counters()["connects"] == 2, what="the reconnection")
        assert link(observation())["binding"] == 1
        counts = link.counters()
    assert counts["oversized_replies"] == 1 and counts["disconnects"] == 1 and counts["reconnect_attempts"] >= 1


def test_the_client_reconnects_with_back_off_after_the_server_restarts():
    first = server(served("nonsemantic"))
    port = first.server.port
    link = remote(first.url)
    try:
        assert link(observation())["binding"] == 0
        first.stop()
        wait_for(lambda: link.counters()["disconnects"] == 1, what="the loss")
        with pytest.raises(LinkDown):
            link(observation())  # nothing to deliver while it is down, and the call does not wait
        down_since = time.monotonic()
        wait_for(lambda: link.counters()["connect_failures"] >= 3, what="retries")
        down_s = time.monotonic() - down_since
        # back-off 0.02 s doubling to 0.2 s: at most 1 + down_s / 0.02 attempts in the time down (far fewer)
        assert link.counters()["connect_attempts"] - 1 <= 2 + down_s / 0.02
        second = ServerThread(ProposalServer([served("nonsemantic")], ServerSettings(port=port))).start()
        try:
            wait_for(lambda: link.connected, what="the reconnection")
            assert link(observation())["binding"] == 0
        finally:
            second.stop()
        counts = link.counters()
        kinds = [event.kind for event in link.drain_events()]
    finally:
        link.close()
    assert counts["connects"] == 2 and counts["disconnects"] >= 1 and counts["reconnect_attempts"] >= 3
    assert counts["unavailable"] == 1
    assert kinds[0] == "vla_connected" and "vla_link_lost" in kinds and kinds.count("vla_connected") == 2
    assert "vla_connect_failed" in kinds


def test_vla_options_are_checked_naming_the_option(tmp_path):
    assert vla_plan("ws://127.0.0.1:9", ("oracle", "nonsemantic"), None, None, "realtime") == (
        "ws://127.0.0.1:9", (("oracle", "oracle"), ("nonsemantic", "nonsemantic")), None, ("oracle", "nonsemantic"))
    everything = vla_plan("ws://127.0.0.1:9/", ("oracle", "nonsemantic", "energy-tank"), None, None, "realtime",
                          named=("oracle",))  # --method all --method oracle
    assert everything.required == ("oracle",) and len(everything.sources) == 3
    assert source_for_method("energy-tank") == "energy-tank"
    for args, message in [((None, ("oracle",), "oracle", None, "realtime"), "go with --vla"),
                          (("ws://127.0.0.1:9", ("oracle",), None, None, "fast"), "real-time pacing"),
                          (("ws://127.0.0.1:9", ("oracle", "nonsemantic"), "oracle", None, "realtime"),
                           "exactly one --method"),
                          (("ws://10.0.0.5:8765", ("oracle",), None, None, "realtime"), "requires a token"),
                          (("ws://127.0.0.1", ("oracle",), None, None, "realtime"), "not understood")]:
        with pytest.raises(ValueError, match=message):
            vla_plan(*args)


def test_the_service_modules_import_no_jax():
    probe = ("import sys; import hardware.wire, hardware.served_sources, hardware.proposal_server, "
             "hardware.remote_service, hardware.serve_cli; "
             "print(sorted(m for m in sys.modules if m == 'jax' or m.startswith(('jax.', 'jaxlib'))))")
    result = subprocess.run([sys.executable, "-c", probe], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "[]"
