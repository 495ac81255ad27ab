"""Helpers for faultplane's tests: bounded waits on conditions, the example nodes."""

from __future__ import annotations

import contextlib
import os
import shutil
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import Any, TypeVar

import pytest

ROOT = Path(__file__).resolve().parent.parent
NODES = ROOT / "examples" / "nodes"
PYTHON = sys.executable
# The console script pip installed next to this interpreter.
FAULTPLANE = str(Path(PYTHON).parent / "faultplane")

T = TypeVar("T")


def node_script(name: str) -> str:
    return str(NODES / name)


def wait_until(condition: Callable[[], T], timeout: float, what: str,
               interval: float = 0.02) -> T:
    """Poll ``condition`` until it returns something truthy; fail naming ``what``."""
    deadline = time.monotonic() + timeout
    while True:
        value = condition()
        if value:
            return value
        if time.monotonic() >= deadline:
            pytest.fail(f"timed out after {timeout:.1f} s waiting for {what}")
        time.sleep(interval)


def received(path: Path) -> list[str]:
    """The ``data`` fields a listener.py recorded, in arrival order."""
    if not path.exists():
        return []
    lines = path.read_text().splitlines()
    return [line.split(" ", 1)[0] for line in lines if line.strip()]


def reordered(chooses: Callable[[int], bool], numbers: Iterable[int], hold: int, *,
              drained: bool = True) -> list[int]:
    """The order ``reorder_messages`` (at a publisher) passes ``numbers`` in: a chosen one
    waits until ``hold`` unchosen ones passed, then follows the last; ``drained``: then
    what is still held, as the exit drains it (``chooses``: the seed's choice of a
    number). The model both plans and the native layer are checked against."""
    order: list[int] = []
    held: list[tuple[int, int]] = []  # (due, number)
    passed = 0
    for n in numbers:
        if chooses(n):
            held.append((passed + hold, n))
            continue
        order.append(n)
        if held:
            passed += 1
            while held and held[0][0] <= passed:
                order.append(held.pop(0)[1])
    return order + [n for _, n in held] if drained else order


def shell_env() -> dict[str, str]:
    """The environment of a fresh shell: none of what a coordinator exports to its process."""
    return {k: v for k, v in os.environ.items()
            if not k.startswith(("FAULTPLANE_", "ROS_", "FASTDDS_"))
            and k not in ("AMENT_PREFIX_PATH", "_ROS_WHEELS_BOOTSTRAP_COMPLETE",
                          "LD_LIBRARY_PATH")}


@contextlib.contextmanager
def serving(queryable: Any, answer: Callable[[Any], None]) -> Iterator[None]:
    """Answer every query of a Zenoh ``queryable`` with ``answer(query)`` (then drop it,
    which sends the final reply) in a thread of the block; the thread is joined at exit."""
    stop = threading.Event()

    def serve() -> None:
        while not stop.is_set():
            query = queryable.try_recv()
            if query is None:
                stop.wait(0.005)
                continue
            try:
                answer(query)
            finally:
                query.drop()

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    try:
        yield
    finally:
        stop.set()
        thread.join(5)


def multithreaded_talker_graph(coord: Any, tmp_path: Path, rate: int, *,
                               native: bool = False) -> tuple[Path, Path, Path, Path]:
    """A listener and ``examples/nodes/mt_talker.py`` (3 threads, 2 timers, at ``rate``;
    ``native``: on the shim, without a Python agent) on ``/mt``, discovered; the
    listener's output and the talker's go/stop/done files."""
    out, go, stop, done = (tmp_path / n for n in ("mt.txt", "mt.go", "mt.stop", "mt.done"))
    coord.spawn([PYTHON, node_script("listener.py"), "--out", str(out), "--topic", "/mt",
                 "--name", "mt_listener"])
    coord.spawn([PYTHON, node_script("mt_talker.py"), "--topic", "/mt", "--threads", "3",
                 "--timers", "2", "--rate", str(rate), "--start-file", str(go),
                 "--stop-file", str(stop), "--done-file", str(done),
                 "--wait-subscribers", "1"], native=native, name="mt_talker")
    coord.wait_for(["/mt_listener", "/mt_talker"], 60)
    wait_until(lambda: coord.graph.subscriptions("/mt") and coord.graph.publishers("/mt"), 30,
               "discovery of /mt")
    return out, go, stop, done


def make_test_certs(directory: Path, addresses: tuple[str, ...] = ("127.0.0.1",)
                    ) -> dict[str, Path]:
    """A throw-away CA, and a server and a client certificate it signed (openssl CLI), for
    ``localhost`` and ``addresses``; a rogue CA and a certificate of its own. Skips the
    test without the openssl command."""
    openssl = shutil.which("openssl")
    if openssl is None:
        pytest.skip("the openssl command is not installed: no certificates for the TLS test")
    paths = {n: directory / f"{n}.pem" for n in ("ca", "server", "client", "rogue_ca",
                                                 "rogue")}
    keys = {n: directory / f"{n}.key" for n in paths}

    def run(*args: str) -> None:
        subprocess.run([openssl, *args], check=True, capture_output=True, timeout=60)

    ext = directory / "leaf.ext"
    names = ",".join(["DNS:localhost", *(f"IP:{a}" for a in addresses)])
    ext.write_text(f"subjectAltName={names}\nbasicConstraints=CA:FALSE\n"
                   "keyUsage=digitalSignature,keyEncipherment\n"
                   "extendedKeyUsage=serverAuth,clientAuth\n")
    for ca in ("ca", "rogue_ca"):
        run("req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes",
            "-keyout", str(keys[ca]), "-out", str(paths[ca]), "-days", "1",
            "-subj", f"/CN=faultplane test {ca}")
    for leaf, ca in (("server", "ca"), ("client", "ca"), ("rogue", "rogue_ca")):
        csr = directory / f"{leaf}.csr"
        run("req", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes",
            "-keyout", str(keys[leaf]), "-out", str(csr), "-subj", "/CN=localhost")
        run("x509", "-req", "-in", str(csr), "-CA", str(paths[ca]), "-CAkey", str(keys[ca]),
            "-CAcreateserial", "-out", str(paths[leaf]), "-days", "1", "-extfile", str(ext))
    return {**paths, **{f"{n}_key": k for n, k in keys.items()}}
