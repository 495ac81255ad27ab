"""rmw_faultplane without processes: its exports, and its seeded choice against Python's."""

from __future__ import annotations

import ctypes
import random
import subprocess
from collections.abc import Iterator

import pytest

from faultplane_agent import native
from faultplane_agent.schedules import MAX_STEPS, Ramp, Steps, ramp, steps
from faultplane_agent.seeded import RECEIVED, BurstChoice, SeededChoice
from tests.native import require_native_layer


def exported_rmw_functions(library: str) -> set[str]:
    out = subprocess.run(["nm", "-D", "--defined-only", library], check=True,
                         capture_output=True, text=True).stdout
    return {fields[2] for fields in map(str.split, out.splitlines())
            if len(fields) == 3 and fields[1] == "T" and fields[2].startswith("rmw_")}


class FpBurst(ctypes.Structure):
    """native/src/fp_burst.h's struct fp_burst."""

    _fields_ = [("threshold", ctypes.c_uint64), ("enter", ctypes.c_uint64),
                ("stay", ctypes.c_uint64), ("all", ctypes.c_int), ("enter_all", ctypes.c_int),
                ("stay_all", ctypes.c_int)]


@pytest.fixture(scope="module")
def shim() -> Iterator[ctypes.CDLL]:
    require_native_layer()
    library = ctypes.CDLL(str(native.library_path()))  # RTLD_LOCAL: nothing interposed here
    library.fp_identity_base.restype = ctypes.c_uint64
    library.fp_identity_base.argtypes = [ctypes.c_longlong, ctypes.c_char_p, ctypes.c_longlong,
                                         ctypes.c_char_p, ctypes.c_char_p,
                                         ctypes.POINTER(ctypes.c_int)]
    library.fp_threshold.restype = ctypes.c_uint64
    library.fp_threshold.argtypes = [ctypes.c_double, ctypes.POINTER(ctypes.c_int)]
    library.fp_chooses.restype = ctypes.c_int
    library.fp_chooses.argtypes = [ctypes.c_uint64, ctypes.c_uint64, ctypes.c_uint64,
                                   ctypes.c_int]
    library.fp_chooses_received.restype = ctypes.c_int
    library.fp_chooses_received.argtypes = [ctypes.c_uint64, ctypes.c_int64, ctypes.c_uint64,
                                            ctypes.c_uint64, ctypes.c_int]
    library.fp_burst_init.restype = None
    library.fp_burst_init.argtypes = [ctypes.POINTER(FpBurst), ctypes.c_double, ctypes.c_double]
    library.fp_burst_chooses.restype = ctypes.c_int
    library.fp_burst_chooses.argtypes = [ctypes.POINTER(FpBurst), ctypes.c_uint64,
                                         ctypes.c_uint64]
    yield library


def test_the_shim_exports_exactly_the_delegates_rmw_functions() -> None:
    require_native_layer()
    delegate = native.ros_prefix() / "lib" / f"lib{native.DEFAULT_DELEGATE}.so"
    ours = exported_rmw_functions(str(native.library_path()))
    theirs = exported_rmw_functions(str(delegate))
    assert ours == theirs, (f"missing: {sorted(theirs - ours)}, extra: {sorted(ours - theirs)}")


def c_choices(shim: ctypes.CDLL, rate: float, seed: int, topic: str, salt: int,
              identity: str, count: int) -> list[int]:
    ok = ctypes.c_int(0)
    base = shim.fp_identity_base(seed, topic.encode(), salt, b"", identity.encode(),
                                 ctypes.byref(ok))
    assert ok.value == 1
    all_ = ctypes.c_int(0)
    bound = shim.fp_threshold(rate, ctypes.byref(all_))
    return [shim.fp_chooses(base, seq, bound, all_.value) for seq in range(1, count + 1)]


@pytest.mark.parametrize(("rate", "seed", "topic", "salt", "identity"), [
    (0.5, 7, "/chatter", 0, "/talker#0"),
    (0.1, 0, "/scan", 3, "/ns/lidar#1"),
    (0.9, -12345678901, "/a/b/c", 12, "/n#0"),
    (1.0, 42, "/chatter", 0, "/talker#0"),
    (0.0, 42, "/chatter", 0, "/talker#0"),
    (0.3333333333333333, 2**62, "/x" * 100, 2**40, "/node_with_a_long_name#7"),
])
def test_the_native_drop_chooses_the_same_messages_as_the_python_one(
        shim: ctypes.CDLL, rate: float, seed: int, topic: str, salt: int,
        identity: str) -> None:
    count = 3000  # three of Python's 1024-message blocks, and part of a fourth
    python = SeededChoice(rate, seed, topic, salt)
    expected = [python.chooses_published(identity, seq) for seq in range(1, count + 1)]
    assert c_choices(shim, rate, seed, topic, salt, identity, count) == expected


@pytest.mark.parametrize(("rate", "seed", "topic", "salt"), [
    (0.5, 7, "/chatter", 0), (0.2, -3, "/scan", 2), (1.0, 1, "/x", 0), (0.0, 1, "/x", 0)])
def test_the_native_drop_at_a_subscriber_chooses_as_the_python_one(
        shim: ctypes.CDLL, rate: float, seed: int, topic: str, salt: int) -> None:
    python = SeededChoice(rate, seed, topic, salt)
    ok, all_ = ctypes.c_int(0), ctypes.c_int(0)
    base = shim.fp_identity_base(seed, topic.encode(), salt, b"", b"rx", ctypes.byref(ok))
    bound = shim.fp_threshold(rate, ctypes.byref(all_))
    rng = random.Random(seed)
    for _ in range(3000):
        stamp, seq = rng.randrange(0, 2**62), rng.randrange(0, 2**40)
        assert shim.fp_chooses_received(base, stamp, seq, bound, all_.value) == \
            python.chooses_received(stamp, seq), (stamp, seq)


@pytest.mark.parametrize(("rate", "burst", "seed", "topic", "salt", "identity"), [
    (0.3, 4.0, 7, "/chatter", 0, "/talker#0"),
    (0.05, 20.0, 0, "/scan", 3, "/ns/lidar#1"),
    (0.5, 1.0, 9, "/chatter", 0, "/talker#0"),  # 1.0: independent, SeededChoice's choices
    (0.9, 1000.0, -5, "/a/b", 12, "/n#0"),
    (1.0, 3.0, 42, "/chatter", 0, "/talker#0"),
    (0.0, 3.0, 42, "/chatter", 0, "/talker#0"),
    (0.2, 2.5, 11, "/chatter", 0, RECEIVED),  # at a subscriber: the chain under "rx"
])
def test_the_native_burst_drop_chooses_the_same_messages_as_the_python_one(
        shim: ctypes.CDLL, rate: float, burst: float, seed: int, topic: str, salt: int,
        identity: str) -> None:
    count = 5000  # several of Python's blocks: the chain's state carries across them
    python = BurstChoice(rate, burst, seed, topic, salt)
    expected = [python.chooses_published(identity, seq) for seq in range(1, count + 1)]
    chain = FpBurst()
    shim.fp_burst_init(ctypes.byref(chain), rate, burst)
    ok = ctypes.c_int(0)
    base = shim.fp_identity_base(seed, topic.encode(), salt, b"", identity.encode(),
                                 ctypes.byref(ok))
    # Asked out of order and from the middle: the C chain keeps no state.
    order = list(range(1, count + 1))
    random.Random(seed).shuffle(order)
    chosen = {seq: shim.fp_burst_chooses(ctypes.byref(chain), base, seq) for seq in order}
    assert [chosen[seq] for seq in range(1, count + 1)] == expected


def test_the_native_noise_draw_is_the_python_one_bit_for_bit(shim: ctypes.CDLL) -> None:
    from faultplane_agent import field_edits

    shim.fp_fields_gaussian.restype = ctypes.c_double
    shim.fp_fields_gaussian.argtypes = [ctypes.c_uint64, ctypes.c_uint64, ctypes.c_uint64]
    rng = random.Random(18)
    for _ in range(2000):
        key, path = rng.getrandbits(64), rng.choice(["ranges", "pose.position.x", "a_b.c1"])
        index = rng.randrange(0, 100_000)
        assert shim.fp_fields_gaussian(key, field_edits.path_hash(path), index) == \
            field_edits.gaussian(key, path, index), (key, path, index)


def test_the_relay_reads_the_shims_counter_words_and_names_one_of_another_form() -> None:
    from faultplane_agent.relay import ShimError, shim_counters

    read = shim_counters(["f1:10:3:0:0:2:0:0", "p1:7:4:0:0:0:0:0"], {"p1"})
    assert read["f1"] == {"seen": 10, "dropped": 3, "delayed": 0, "overflowed": 0,
                          "duplicated": 2, "reordered": 0, "mutated": 0}
    assert read["p1"]["cut"] == 4 and "dropped" not in read["p1"]
    assert shim_counters([], set()) == {}
    # A shim built before a counter was added (six numbers) is named, never read as zeros.
    for word in ("f1:10:3:0:0:2:0", "f1:10:3:0:0:2:0:0:9", "f1:10:x:0:0:2:0:0"):
        with pytest.raises(ShimError, match="another build"):
            shim_counters([word], set())


class FpSchedule(ctypes.Structure):
    """native/src/fp_schedule.h's struct fp_schedule."""

    _fields_ = [("ramp", ctypes.c_int), ("start", ctypes.c_double), ("end", ctypes.c_double),
                ("over_s", ctypes.c_double), ("count", ctypes.c_int),
                ("times", ctypes.c_double * MAX_STEPS), ("values", ctypes.c_double * MAX_STEPS)]


def c_schedule(schedule: Ramp | Steps) -> FpSchedule:
    c = FpSchedule()
    if isinstance(schedule, Ramp):
        c.ramp, c.start, c.end, c.over_s = 1, schedule.start, schedule.end, schedule.over_s
    else:
        c.count = len(schedule.points)
        for i, (t_s, value) in enumerate(schedule.points):
            c.times[i], c.values[i] = t_s, value
    return c


def test_the_native_schedule_is_in_force_with_the_python_value_at_every_instant(
        shim: ctypes.CDLL) -> None:
    shim.fp_schedule_at.restype = ctypes.c_double
    shim.fp_schedule_at.argtypes = [ctypes.POINTER(FpSchedule), ctypes.c_double]
    rng = random.Random(18)
    for n in range(300):
        if n % 2:
            schedule: Ramp | Steps = ramp(rng.uniform(0, 100), rng.uniform(0, 100),
                                          rng.uniform(0.01, 30))
            instants = [0.0, schedule.over_s, -1.0]
        else:
            times = sorted({round(rng.uniform(0, 60), rng.choice([0, 1, 3, 9]))
                            for _ in range(rng.randrange(1, MAX_STEPS + 1))})
            schedule = steps([(t, rng.uniform(0, 1)) for t in times])
            instants = [*times, *(t - 1e-9 for t in times), *(t + 1e-9 for t in times)]
        instants += [rng.uniform(-1, 70) for _ in range(200)]
        c = c_schedule(schedule)
        for t_s in instants:
            assert shim.fp_schedule_at(ctypes.byref(c), t_s) == schedule.at(t_s), (schedule, t_s)


def test_the_relay_writes_a_schedule_as_the_shim_reads_it() -> None:
    from faultplane_agent.protocol import FaultSpec
    from faultplane_agent.relay import MAX_LINE, schedule_lines, shim_install, start_line

    points = [(i * 0.05, (i % 7) / 7) for i in range(MAX_STEPS)]
    spec = FaultSpec(fault_id="f1", kind="drop", topic="/chatter",
                     params={"rate": steps(points).to_wire(), "seed": 3, "salt": 4})
    lines = schedule_lines(spec)
    assert shim_install(spec) == "install f1 drop /chatter steps:1000 3 4 *"
    assert all(len(line) < MAX_LINE - 64 for line in lines)
    read: list[tuple[float, float]] = []
    for line in lines:  # steps <id> <first> <count> <t:v,...>, in order
        word, fault_id, first, count, pairs = line.split(" ")
        assert (word, fault_id, int(first), int(count)) == ("steps", "f1", len(read), 1000)
        read += [(float(t), float(v)) for t, v in (p.split(":") for p in pairs.split(","))]
    assert read == points
    spec.params["rate"] = ramp(0.0, 1.0, 2.5).to_wire()
    assert schedule_lines(spec) == []
    assert shim_install(spec) == "install f1 drop /chatter ramp:0.0:1.0:2.5 3 4 *"
    assert start_line("f1", 1765940000.123456789) == "start f1 1765940000123456768"
