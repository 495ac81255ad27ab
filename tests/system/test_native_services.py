"""Services in native processes: drop_requests and delay_responses at C servers (and rclpy
servers on rmw_faultplane), partitions that cut service edges.

The C server and client (native/nodes/service_server.c, service_client.c) are
examples/nodes/service_server.py's "basic" server and service_client.py's batch mode in C,
on test_msgs/srv/BasicTypes: the same request numbers, outcome lines and call records, so
test_service_faults.py's ServiceGraph reads them.
"""

from __future__ import annotations

import ctypes
import itertools
import math
import struct
import time
from pathlib import Path
from typing import Any

import pytest

from faultplane import (
    Coordinator,
    FaultInstallError,
    corrupt_responses,
    delay_messages,
    delay_responses,
    drop_requests,
    partition,
)
from faultplane_agent import native
from tests.fake_relay import FakeRelay, shim_on
from tests.helpers import PYTHON, node_script, received, wait_until
from tests.native import c_node, require_native_layer
from tests.system.test_reliability import assert_nothing_installed
from tests.system.test_service_faults import Outcome, expected_drops

pytestmark = [pytest.mark.system, pytest.mark.native]


@pytest.fixture(scope="module")
def build_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    require_native_layer()
    return tmp_path_factory.mktemp("c_nodes")


def announced(coord: Coordinator, service: str, role: str, node: str) -> bool:
    return any(s["service"] == service and s["role"] == role and s["node"] == node
               for a in coord.agents() for s in a.services)


def c_server(coord: Coordinator, build_dir: Path, tmp: Path, name: str, service: str) -> Path:
    """A C server on the shim, announced by its agent (the relay); its call records."""
    calls = tmp / f"{name}_calls.txt"
    coord.spawn([c_node("service_server", build_dir), name, service, str(calls)], native=True)
    wait_until(lambda: announced(coord, service, "server", f"/{name}")
               and bool(coord.graph.service_servers(service)), 60,
               f"/{name} serving {service} on the graph and in its agent")
    return calls


def py_server(coord: Coordinator, tmp: Path, name: str, service: str, *,
              native: bool) -> Path:
    calls = tmp / f"{name}_calls.txt"
    coord.spawn([PYTHON, node_script("service_server.py"), "--type", "basic", "--name", name,
                 "--out", str(calls), "--service", service], native=native)
    wait_until(lambda: announced(coord, service, "server", f"/{name}")
               and bool(coord.graph.service_servers(service)), 60,
               f"/{name} serving {service} on the graph and in its agent")
    return calls


def py_client(coord: Coordinator, tmp: Path, name: str, service: str, count: int,
              deadline_s: float, *, native: bool = False) -> tuple[Path, Path]:
    out, start = tmp / f"{name}.txt", tmp / f"{name}.go"
    coord.spawn([PYTHON, node_script("service_client.py"), "--type", "basic", "--name", name,
                 "--out", str(out), "--count", str(count), "--deadline-s", str(deadline_s),
                 "--start-file", str(start), "--service", service], native=native)
    wait_until(Path(f"{out}.ready").exists, 60, f"/{name} to see its server")
    return start, out


def c_client(coord: Coordinator, build_dir: Path, tmp: Path, name: str, service: str,
             count: int, deadline_s: float, servers: int = 1) -> tuple[Path, Path]:
    """A C client on the shim, ready once its own graph counts ``servers`` servers."""
    out, start = tmp / f"{name}.txt", tmp / f"{name}.go"
    coord.spawn([c_node("service_client", build_dir), name, service, str(out), str(count),
                 str(int(deadline_s * 1000)), str(start), str(servers)], native=True)
    wait_until(Path(f"{out}.ready").exists, 60, f"/{name} to see its {servers} server(s)")
    return start, out


def run(start: Path, out: Path, timeout: float = 60.0) -> list[Outcome]:
    start.touch()
    wait_until(Path(f"{out}.done").exists, timeout,
               f"{out.name}: every response or its deadline")
    return [Outcome(line) for line in out.read_text().splitlines()]


def served(calls: Path) -> list[int]:
    if not calls.exists():
        return []
    return sorted(int(line.split(" ")[1]) for line in calls.read_text().splitlines())


def lost(outcomes: list[Outcome]) -> set[int]:
    return {o.n for o in outcomes if not o.ok}


def test_drop_requests_at_a_c_server_drops_the_requests_the_python_agent_drops(
        faultplane: Coordinator, build_dir: Path, tmp_path: Path) -> None:
    """Parity: the seeded decisions at a C server are expected_drops's, the Python
    agent's (test_service_faults pins those at an rclpy server): the same key (the
    request's repr, written from the C introspection type support) and sequence numbers."""
    count, rate, seed = 200, 0.3, 11
    calls = c_server(faultplane, build_dir, tmp_path, "c_server", "/drop_svc")
    start, out = py_client(faultplane, tmp_path, "client", "/drop_svc", count, 4.0)
    with drop_requests("/drop_svc", rate, seed=seed) as fault:
        assert fault.placement == "server"
        outcomes = run(start, out)
    dropped = lost(outcomes)
    assert dropped == expected_drops("/drop_svc", rate, seed, count)
    assert 0 < len(dropped) < count
    # A dropped request never reached the C server's loop; every other one did, once.
    assert served(calls) == sorted(set(range(1, count + 1)) - dropped)
    counters = fault.counters.total
    assert (counters["seen"], counters["dropped"]) == (count, len(dropped)), counters
    assert all(o.field == f"{o.n}|/drop_svc:{o.n}" for o in outcomes if o.ok)


def test_drop_requests_at_an_rclpy_server_on_the_shim_with_a_c_client(
        faultplane: Coordinator, build_dir: Path, tmp_path: Path) -> None:
    """An rclpy server on rmw_faultplane (no Python agent) drops in the shim what the
    Python agent would; the C client's calls are numbered as the Python client's."""
    count, rate, seed = 120, 0.4, 5
    calls = py_server(faultplane, tmp_path, "py_server", "/shim_svc", native=True)
    start, out = c_client(faultplane, build_dir, tmp_path, "c_client", "/shim_svc", count, 4.0)
    with drop_requests("/shim_svc", rate, seed=seed) as fault:
        assert fault.placement == "server"
        outcomes = run(start, out)
    dropped = lost(outcomes)
    assert dropped == expected_drops("/shim_svc", rate, seed, count)
    assert served(calls) == sorted(set(range(1, count + 1)) - dropped)
    assert fault.counters.total["dropped"] == len(dropped)
    # Once the block is gone, every request is answered again.
    start, out = c_client(faultplane, build_dir, tmp_path, "c_client2", "/shim_svc", 10, 4.0)
    assert not lost(run(start, out))


def test_delay_responses_at_a_c_server_holds_every_response_and_loses_none(
        faultplane: Coordinator, build_dir: Path, tmp_path: Path) -> None:
    # A hold well above what discovery and a loaded machine add to a call (a first
    # response can wait hundreds of ms for the reply writer's match), so the batch after
    # the block tells the hold's absence apart.
    count, ms, jitter = 20, 1000.0, 200.0
    calls = c_server(faultplane, build_dir, tmp_path, "c_server", "/slow_svc")
    start, out = c_client(faultplane, build_dir, tmp_path, "c_client", "/slow_svc", count, 5.0)
    with delay_responses("/slow_svc", ms, jitter_ms=jitter) as fault:
        assert fault.placement == "server"
        outcomes = run(start, out)
    assert all(o.ok for o in outcomes), [o.n for o in outcomes if not o.ok]
    # Held at least ms - jitter/2 each; the server answered every request at once.
    latencies = [o.latency_ms for o in outcomes if o.latency_ms is not None]
    assert min(latencies) >= ms - jitter / 2, latencies
    assert served(calls) == list(range(1, count + 1))
    assert all(o.field == f"{o.n}|/slow_svc:{o.n}" for o in outcomes)
    counters = fault.counters.total
    assert (counters["seen"], counters["delayed"], counters["overflowed"]) == (count, count, 0)
    # Gone with the block: a new batch is answered without the hold.
    start, out = c_client(faultplane, build_dir, tmp_path, "c_client2", "/slow_svc", 5, 5.0)
    after = run(start, out)
    assert all(o.ok for o in after)
    assert max(o.latency_ms or 0.0 for o in after) < ms - jitter / 2


def test_a_delay_responses_exit_at_a_c_server_drains_the_held_responses_within_max_drain_ms(
        faultplane: Coordinator, build_dir: Path, tmp_path: Path) -> None:
    # Held 8 s, far past the block: its exit sends them on the drain's pace (within
    # max_drain_ms) and returns once they are out, as a Python server's exit does.
    count, ms, max_drain_ms = 10, 8000.0, 500
    calls = c_server(faultplane, build_dir, tmp_path, "c_server", "/drain_svc")
    start, out = c_client(faultplane, build_dir, tmp_path, "c_client", "/drain_svc", count,
                          30.0)
    with delay_responses("/drain_svc", ms, max_drain_ms=max_drain_ms) as fault:
        start.touch()
        wait_until(lambda: served(calls) == list(range(1, count + 1)), 30,
                   f"the server to answer all {count} requests (have {served(calls)})")
        wait_until(lambda: fault.read_counters().total["delayed"] == count, 30,
                   f"all {count} responses held")
        exit_started = time.monotonic()
    exit_s = time.monotonic() - exit_started
    outcomes = run(start, out, timeout=30.0)
    assert all(o.ok for o in outcomes), [o.n for o in outcomes if not o.ok]
    latencies = [o.latency_ms or 0.0 for o in outcomes]
    assert max(latencies) < ms / 2, f"sent at their hold, not at the exit: {latencies}"
    assert fault.counters.total["drained"] == count
    assert exit_s < max_drain_ms / 1000.0 + 1.0 + 2.0, f"the exit took {exit_s:.2f} s"
    assert fault.counters.drain_s <= max_drain_ms / 1000.0 + 1.0


def test_held_responses_do_not_let_a_topic_overtake_its_delay_line_in_the_same_process(
        faultplane: Coordinator, build_dir: Path, tmp_path: Path) -> None:
    # One process publishes /ts_chatter and serves /ts_svc. The responses the delay
    # thread holds and sends must count on its line as held messages do: each once took
    # the count one below zero, so after a topic delay's exit the publish path's idle
    # test saw nothing held and new messages went before the held backlog.
    heard_out = tmp_path / "heard.txt"
    faultplane.spawn([c_node("talking_server", build_dir), "talking_server", "/ts_chatter",
                      "/ts_svc", "5"], native=True)
    wait_until(lambda: announced(faultplane, "/ts_svc", "server", "/talking_server"), 60,
               "/talking_server serving /ts_svc in its agent")
    faultplane.spawn([PYTHON, node_script("listener.py"), "--topic", "/ts_chatter",
                      "--out", str(heard_out)])
    wait_until(lambda: len(received(heard_out)) >= 10, 60, "/ts_chatter heard")
    # More responses than the topic's backlog below (so that count stayed at or under
    # zero all through the backlog).
    start, out = c_client(faultplane, build_dir, tmp_path, "c_client", "/ts_svc", 100, 10.0)
    with delay_responses("/ts_svc", 20.0) as responses:
        assert not lost(run(start, out))
    assert responses.counters.total["delayed"] == 100
    with delay_messages("/ts_chatter", 200.0) as delay:
        assert delay.placement == "publisher"
        held_from = len(received(heard_out))
        wait_until(lambda: len(received(heard_out)) >= held_from + 20, 30,
                   "messages through the delay")
    # Past the exit: the held backlog, then the new ones behind it.
    wait_until(lambda: len(received(heard_out)) >= held_from + 200, 30,
               "200 messages past the delay's exit")
    seqs = [int(data) for data in received(heard_out)]
    overtaken = [(a, b) for a, b in itertools.pairwise(seqs) if b < a]
    assert not overtaken, f"newer messages went before held ones: {overtaken[:5]}"


def test_corrupt_responses_on_a_c_server_runs_at_the_python_clients(
        faultplane: Coordinator, build_dir: Path, tmp_path: Path) -> None:
    """A Python mutator cannot run in a native server: the placement looks past it, to the
    clients (as a topic's placement looks past a native publisher)."""
    c_server(faultplane, build_dir, tmp_path, "c_server", "/edit_svc")
    start, out = py_client(faultplane, tmp_path, "client", "/edit_svc", 5, 5.0)

    def negated(response):  # type: ignore[no-untyped-def]
        response.int32_value = -response.int32_value
        return response

    with corrupt_responses("/edit_svc", negated) as fault:
        assert fault.placement == "client"
        outcomes = run(start, out)
    assert [o.field for o in outcomes] == [f"{-n}|/edit_svc:{n}" for n in range(1, 6)]
    assert fault.counters.total["mutated"] == 5


def bare_server(coord: Coordinator, tmp: Path, service: str) -> Path:
    """A Python server without an agent: the service faults sit at the clients."""
    calls = tmp / "bare_calls.txt"
    coord.spawn([PYTHON, node_script("service_server.py"), "--type", "basic", "--name",
                 "bare_server", "--service", service, "--out", str(calls)], agent=False)
    wait_until(lambda: bool(coord.graph.service_servers(service)), 60,
               f"{service}'s server on the graph")
    return calls


@pytest.mark.parametrize("client", ["c", "rclpy"])
def test_drop_requests_at_a_native_client_drops_the_calls_the_python_agent_drops(
        faultplane: Coordinator, build_dir: Path, tmp_path: Path, client: str) -> None:
    """Placed at the clients (the server has no agent): a native client's calls (C, or
    rclpy on the shim) are numbered from 1 as the Python agent's client numbers them, a
    dropped request is never sent."""
    count, rate, seed = 120, 0.3, 11
    calls = bare_server(faultplane, tmp_path, "/bare_svc")
    if client == "c":
        start, out = c_client(faultplane, build_dir, tmp_path, "n_client", "/bare_svc",
                              count, 3.0)
    else:
        start, out = py_client(faultplane, tmp_path, "n_client", "/bare_svc", count, 3.0,
                               native=True)
    wait_until(lambda: announced(faultplane, "/bare_svc", "client", "/n_client"), 60,
               "/n_client announced by its agent")
    with drop_requests("/bare_svc", rate, seed=seed) as fault:
        assert fault.placement == "client"
        outcomes = run(start, out)
    dropped = lost(outcomes)
    assert dropped == expected_drops("/bare_svc", rate, seed, count)
    assert served(calls) == sorted(set(range(1, count + 1)) - dropped)
    counters = fault.counters.total
    assert (counters["seen"], counters["dropped"]) == (count, len(dropped)), counters


def test_a_service_kind_the_shim_cannot_apply_at_a_native_client_fails_the_block(
        faultplane: Coordinator, build_dir: Path, tmp_path: Path) -> None:
    """A server without an agent puts delay_responses at the clients; the shim holds
    responses at servers only: the entry fails naming it, and nothing stays installed."""
    bare_server(faultplane, tmp_path, "/bare_svc")
    c_client(faultplane, build_dir, tmp_path, "c_client", "/bare_svc", 1, 1.0)
    wait_until(lambda: announced(faultplane, "/bare_svc", "client", "/c_client"), 60,
               "/c_client announced by its agent")
    with pytest.raises(FaultInstallError, match="delay_responses at the client"):
        with delay_responses("/bare_svc", 100):
            pass
    assert_nothing_installed(faultplane)


SIDE_A = ["/c_far"]
SIDE_B = ["/c_server", "/c_near"]


@pytest.mark.parametrize("direction", ["both", "a_to_b", "b_to_a"])
def test_a_partition_cuts_a_service_edge_across_it_and_keeps_one_on_the_same_side(
        faultplane: Coordinator, build_dir: Path, tmp_path: Path, direction: str) -> None:
    """/c_far (side a) calls the C server (side b) across the partition: its requests are
    cut at the server (a to b: the request's header names the client's reply reader), or
    its responses (b to a: where the server sends them, the header naming the client
    too); /c_near, on the server's side, is answered throughout."""
    count = 10
    calls = c_server(faultplane, build_dir, tmp_path, "c_server", "/part_svc")
    far = c_client(faultplane, build_dir, tmp_path, "c_far", "/part_svc", count, 2.0)
    near = c_client(faultplane, build_dir, tmp_path, "c_near", "/part_svc", count, 2.0)
    with partition(SIDE_A, SIDE_B, direction=direction) as cut:
        far_outcomes, near_outcomes = run(*far), run(*near)
    assert lost(far_outcomes) == set(range(1, count + 1))
    assert not lost(near_outcomes)
    # Requests cut at the server never reached it; responses cut at the client did.
    requests_cut = direction in ("both", "a_to_b")
    assert served(calls) == sorted([*range(1, count + 1)] * (1 if requests_cut else 2))
    assert cut.counters.cut == count
    cutting = {pid for pid, row in cut.counters.per_process.items() if row["cut"] > 0}
    assert cutting == {a.pid for a in faultplane.agents() if "/c_server" in a.nodes}
    # Gone with the block: /c_far is answered again.
    start, out = c_client(faultplane, build_dir, tmp_path, "c_far2", "/part_svc", 3, 5.0)
    assert not lost(run(start, out))


def test_a_partition_with_a_server_on_each_side_cuts_the_far_servers_responses(
        faultplane: Coordinator, build_dir: Path, tmp_path: Path) -> None:
    """One client, a server on each side of a one-way cut (a to b): the request reaches
    both (b to a is open), the far server's response is cut where it sends it (the
    client's take cannot tell the two servers' responses apart), and the near server's,
    held 400 ms so the two are told apart by latency, answers every call."""
    count, hold_ms = 10, 400.0
    far_calls = c_server(faultplane, build_dir, tmp_path, "c_far_server", "/both_svc")
    near_calls = c_server(faultplane, build_dir, tmp_path, "c_near_server", "/both_svc")
    # (CI: a client that had matched only the near server sent the far one nothing)
    start, out = c_client(faultplane, build_dir, tmp_path, "c_client", "/both_svc", count,
                          10.0, servers=2)
    with delay_responses("/both_svc", hold_ms, nodes=["/c_near_server"]), \
            partition(["/c_far_server"], ["/c_client", "/c_near_server"],
                      direction="a_to_b") as cut:
        outcomes = run(start, out)
        wait_until(lambda: served(far_calls) == list(range(1, count + 1)), 10,
                   f"the far server to take every request (has {served(far_calls)})")
    assert not lost(outcomes)
    assert served(near_calls) == list(range(1, count + 1))
    # Every call answered by the near server only: the far one answers at once.
    latencies = [o.latency_ms or 0.0 for o in outcomes]
    assert min(latencies) >= hold_ms, f"a far server's response got across: {latencies}"
    assert cut.counters.cut == count
    cutting = {pid for pid, row in cut.counters.per_process.items() if row["cut"] > 0}
    assert cutting == {a.pid for a in faultplane.agents() if "/c_far_server" in a.nodes}


def test_a_response_held_before_a_partition_opens_is_cut_when_it_is_sent(
        faultplane: Coordinator, build_dir: Path, tmp_path: Path) -> None:
    """The C server holds every response 8 s (delay_responses); a partition cutting the
    server off from its client opens while they are held: each is checked against it
    when the delay thread sends it, as a fresh one is, so none gets across."""
    count, hold_ms = 10, 8000.0
    calls = c_server(faultplane, build_dir, tmp_path, "c_server", "/held_svc")
    start, out = c_client(faultplane, build_dir, tmp_path, "c_far", "/held_svc", count, 12.0)
    with delay_responses("/held_svc", hold_ms) as held:
        start.touch()
        sent = time.monotonic()
        wait_until(lambda: served(calls) == list(range(1, count + 1))
                   and held.read_counters().delayed == count, 10,
                   f"the server to answer every call and each response held (served "
                   f"{served(calls)}, held {held.counters.delayed})")
        with partition(["/c_far"], ["/c_server"], direction="b_to_a") as cut:
            # (the entry takes about 3 s on a loaded machine: well within the hold)
            assert time.monotonic() - sent < hold_ms / 1000, "opened after the responses went"
            wait_until(Path(f"{out}.done").exists, 30, "the client's deadline")
    outcomes = [Outcome(line) for line in out.read_text().splitlines()]
    assert lost(outcomes) == set(range(1, count + 1)), "a held response got across"
    assert cut.counters.cut == count
    # Cut where the server sends them (not left to the client's take, which cuts only
    # when every server is across, and not at all in a client off the shim).
    cutting = {pid for pid, row in cut.counters.per_process.items() if row["cut"] > 0}
    assert cutting == {a.pid for a in faultplane.agents() if "/c_server" in a.nodes}


class CString(ctypes.Structure):
    _fields_ = [("data", ctypes.c_char_p), ("size", ctypes.c_size_t),
                ("capacity", ctypes.c_size_t)]


class CBasicTypesRequest(ctypes.Structure):
    """test_msgs__srv__BasicTypes_Request, as rosidl_generator_c lays it out."""

    _fields_ = [("bool_value", ctypes.c_bool), ("byte_value", ctypes.c_uint8),
                ("char_value", ctypes.c_uint8), ("float32_value", ctypes.c_float),
                ("float64_value", ctypes.c_double), ("int8_value", ctypes.c_int8),
                ("uint8_value", ctypes.c_uint8), ("int16_value", ctypes.c_int16),
                ("uint16_value", ctypes.c_uint16), ("int32_value", ctypes.c_int32),
                ("uint32_value", ctypes.c_uint32), ("int64_value", ctypes.c_int64),
                ("uint64_value", ctypes.c_uint64), ("string_value", CString)]


def as_float32(value: float) -> float:
    """What an rclpy server sees of a float32 field: the C float, widened."""
    return float(struct.unpack("f", struct.pack("f", value))[0])


REPR_CASES: list[dict[str, Any]] = [
    {},
    {"bool_value": True, "byte_value": b"'", "char_value": 255, "int8_value": -128,
     "uint8_value": 255, "int16_value": -32768, "uint16_value": 65535,
     "int32_value": -2**31, "uint32_value": 2**32 - 1, "int64_value": -2**63,
     "uint64_value": 2**64 - 1},
    *({"float64_value": x, "float32_value": as_float32(x)}
      for x in (-0.0, 1.0, 0.1, 1e-5, 1e-4, 1.5e-7, 1e15, 1e16, 123456789.123, 1.5e300,
                5e-324, 2.5, -3.75e-3, math.inf, -math.inf, math.nan, 1 / 3)),
    *({"byte_value": bytes([b])} for b in (0, 9, 10, 13, 34, 39, 65, 92, 127, 200)),
    *({"string_value": text} for text in ("", "a'b", 'a"b', "a'\"b", "t\tn\nr\r\\",
                                          "\x01\x1f\x7f", "é ü 日本", "\xa0\xad\x85",
                                          "/drop_svc:7")),
]


def test_the_shims_request_repr_is_rclpys(tmp_path: Path) -> None:
    """drop_requests' key at a native server is the digest of the request's repr: the
    shim writes it from the C introspection type support as rosidl_generator_py's
    __repr__ does (floats shortest, strings quoted and escaped as CPython's)."""
    require_native_layer()
    from test_msgs.srv import BasicTypes

    shim = ctypes.CDLL(str(native.library_path()))
    shim.fp_request_repr.restype = ctypes.c_int
    shim.fp_request_repr.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_char_p,
                                     ctypes.c_size_t]
    support = ctypes.CDLL(str(native.ros_prefix() / "lib" /
                              "libtest_msgs__rosidl_typesupport_c.so"))
    handle = support.rosidl_typesupport_c__get_message_type_support_handle__test_msgs__srv__BasicTypes_Request  # noqa: E501
    handle.restype = ctypes.c_void_p
    type_support = handle()
    for fields in REPR_CASES:
        expected = repr(BasicTypes.Request(**fields))
        c_fields = dict(fields)
        text = c_fields.pop("string_value", "").encode()
        c_fields["byte_value"] = c_fields.get("byte_value", b"\x00")[0]
        request = CBasicTypesRequest(**c_fields,
                                     string_value=CString(text, len(text), len(text) + 1))
        out = ctypes.create_string_buffer(4096)
        length = shim.fp_request_repr(type_support, ctypes.byref(request), out, len(out))
        assert length >= 0, fields
        assert out.value.decode() == expected, fields


ARRAYS_SERVER = """
import rclpy
from rclpy.node import Node
from test_msgs.srv import Arrays, BasicTypes
rclpy.init()
node = Node("arr_server")
node.create_service(Arrays, "/arr_svc", lambda request, response: response)
node.create_service(BasicTypes, "/basic_svc", lambda request, response: response)
rclpy.spin(node)
"""


def test_drop_requests_on_a_request_type_the_shim_cannot_key_is_refused(
        faultplane: Coordinator, tmp_path: Path) -> None:
    """The key is the request's repr; the shim writes it for scalar fields and nested
    messages: a request type with arrays is refused at install, naming the field, and
    nothing is installed; a keyable service of the same process installs."""
    require_native_layer()
    relay = FakeRelay(tmp_path / "relay.sock")
    with shim_on(relay, [PYTHON, "-c", ARRAYS_SERVER],
                 faultplane.env(native=True, agent=False)):
        lines: list[str] = []
        wait_until(lambda: (lines.append(relay.next_line(30)) or
                            "srv + /arr_server /basic_svc test_msgs/srv/BasicTypes 0" in lines),
                   60, "the shim announcing both servers")
        assert "srv + /arr_server /arr_svc test_msgs/srv/Arrays 0" in lines
        answer = relay.ask("install r1 f1 drop_requests /arr_svc 0.5 1 0 *")
        assert answer.startswith("err drop_requests on /arr_svc: the shim cannot key requests "
                                 "of test_msgs__srv__Arrays_Request: its field "), answer
        assert answer.endswith("is an array or sequence"), answer
        assert relay.ask("counters r2") == "ok "
        assert relay.ask("install r3 f2 drop_requests /basic_svc 0.5 1 0 *") == "ok"
        assert relay.ask("counters r4") == "ok f2:0:0:0:0:0:0:0"
