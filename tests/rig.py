"""A multi-host rig on one machine: network namespaces on a bridge, each an isolated "host".

Every host of a :class:`Rig` is a network namespace with one interface (``eth0``, a veth
pair whose other end is on a bridge) and a private address on ``10.77.0.0/24``, plus its
own PID, UTS (host name) and mount namespace (``unshare --pid --uts --mount-proc``): a
process there sees only its host's processes and its host's name, so process control
cannot reach across hosts by accident. The bridge itself lives in a namespace of its own
(the rig's "switch"): nothing is added to the machine's own network, not even an address.

The hosts share the machine's file system (as an NFS home would): a run's ``session.json``
and secret are read where the coordinator wrote them.

Processes of a host are started with ``nsenter`` into the namespaces of the host's first
process (its "init", ``sleep infinity`` as PID 1): killing it ends every process of that
host (the kernel kills a PID namespace with its init). Teardown ends the processes this rig
started, then each host's init, then deletes the namespaces it created (by name), however
the test ended.
"""

from __future__ import annotations

import contextlib
import os
import secrets
import shutil
import signal
import subprocess
import time
from collections.abc import Mapping, Sequence
from pathlib import Path

SUBNET = "10.77.0"
PREFIX_LENGTH = 24
INIT_WAIT_S = 10.0


class RigUnavailable(Exception):
    """The machine cannot host a rig (not root, no ``ip``/``unshare``/``nsenter``)."""


def unavailable_reason() -> str | None:
    """Why a rig cannot be built here (one line), or None when it can."""
    if os.geteuid() != 0:
        return "multihost rig needs root (network and PID namespaces)"
    missing = [tool for tool in ("ip", "unshare", "nsenter") if shutil.which(tool) is None]
    if missing:
        return f"multihost rig needs {', '.join(missing)} (iproute2, util-linux)"
    return None


def _ip(*args: str) -> None:
    result = subprocess.run(["ip", *args], capture_output=True, text=True, timeout=10)
    if result.returncode != 0:
        raise RuntimeError(f"ip {' '.join(args)}: {result.stderr.strip()}")


class Host:
    """One host of the rig: a network namespace, its address, and its init process."""

    def __init__(self, rig: Rig, name: str, index: int) -> None:
        self.rig = rig
        self.name = name  # the host name processes there see (socket.gethostname())
        self.netns = f"{rig.prefix}-{index}"
        self.switch_port = f"{rig.prefix[-6:]}p{index}"  # on the bridge (<= 15 chars)
        self.address = f"{SUBNET}.{index + 1}"
        self.init: subprocess.Popen[bytes] | None = None
        self.init_pid = 0  # PID 1 of the host's PID namespace, as this machine numbers it
        self.processes: list[subprocess.Popen[bytes]] = []

    def endpoint(self, port: int, protocol: str = "tcp") -> str:
        return f"{protocol}/{self.address}:{port}"

    def create(self) -> None:
        rig = self.rig
        _ip("netns", "add", self.netns)
        _ip("-n", rig.switch, "link", "add", self.switch_port, "type", "veth",
            "peer", "name", "eth0", "netns", self.netns)
        _ip("-n", rig.switch, "link", "set", self.switch_port, "master", "br0", "up")
        _ip("-n", self.netns, "addr", "add", f"{self.address}/{PREFIX_LENGTH}", "dev", "eth0")
        _ip("-n", self.netns, "link", "set", "lo", "up")
        _ip("-n", self.netns, "link", "set", "eth0", "up")
        self._multicast_route()
        ready = rig.directory / f"{self.name}.ready"
        self.init = subprocess.Popen(
            ["ip", "netns", "exec", self.netns, "unshare", "--pid", "--uts", "--fork",
             "--mount-proc", "--kill-child", "sh", "-c",
             'hostname "$1" && touch "$2" && exec sleep infinity', "init", self.name,
             str(ready)], start_new_session=True)
        deadline = time.monotonic() + INIT_WAIT_S
        while not ready.exists():
            if self.init.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"host {self.name}: its init did not start "
                                   f"(exit {self.init.poll()})")
            time.sleep(0.01)
        self.init_pid = self._init_pid()

    def _multicast_route(self) -> None:
        # DDS discovery (SUBNET range) multicasts to 239.255.0.1: route it to the bridge.
        _ip("-n", self.netns, "route", "replace", "224.0.0.0/4", "dev", "eth0")

    def _init_pid(self) -> int:
        assert self.init is not None
        # ip netns exec execs unshare, which forks the namespace's PID 1.
        deadline = time.monotonic() + INIT_WAIT_S
        while time.monotonic() < deadline:
            children = Path(f"/proc/{self.init.pid}/task/{self.init.pid}/children")
            pids = children.read_text().split() if children.exists() else []
            if pids:
                return int(pids[0])
            time.sleep(0.01)
        raise RuntimeError(f"host {self.name}: no PID 1 under unshare {self.init.pid}")

    def command(self, argv: Sequence[str]) -> list[str]:
        """``argv`` run inside this host (its network, PID, UTS and mount namespaces)."""
        return ["nsenter", "--target", str(self.init_pid), "--net", "--pid", "--uts",
                "--mount", f"--wd={os.getcwd()}", "--", *argv]

    def popen(self, argv: Sequence[str], *, env: Mapping[str, str] | None = None,
              log: Path | None = None) -> subprocess.Popen[bytes]:
        """Start ``argv`` on this host (ended at the rig's teardown); output to ``log``."""
        out = open(log, "ab") if log is not None else subprocess.DEVNULL  # noqa: SIM115
        try:
            proc = subprocess.Popen(self.command(argv), env=dict(env or os.environ),
                                    stdout=out, stderr=subprocess.STDOUT,
                                    start_new_session=True)
        finally:
            if log is not None:
                out.close()  # type: ignore[union-attr]
        self.processes.append(proc)
        return proc

    def run(self, argv: Sequence[str], timeout: float = 30.0) -> subprocess.CompletedProcess[str]:
        """Run ``argv`` on this host to completion."""
        return subprocess.run(self.command(argv), capture_output=True, text=True,
                              timeout=timeout)

    def cut_link(self) -> None:
        """Unplug this host from the bridge (its side of the link loses carrier)."""
        _ip("-n", self.rig.switch, "link", "set", self.switch_port, "down")

    def restore_link(self) -> None:
        _ip("-n", self.rig.switch, "link", "set", self.switch_port, "up")
        self._multicast_route()

    def netem(self, *spec: str) -> None:
        """A netem qdisc on this host's interface (``netem("loss", "100%")``)."""
        _ip_tc = ["tc", "qdisc", "replace", "dev", "eth0", "root", "netem", *spec]
        result = subprocess.run(["ip", "netns", "exec", self.netns, *_ip_tc],
                                capture_output=True, text=True, timeout=10)
        if result.returncode != 0:
            raise RuntimeError(f"{' '.join(_ip_tc)}: {result.stderr.strip()}")

    def stop(self) -> None:
        for proc in reversed(self.processes):
            _end(proc)
        if self.init is not None:
            # unshare --kill-child SIGKILLs the host's PID 1 when it ends, and the kernel
            # then kills every process left there.
            _end(self.init)
            if self.init_pid and _is_init(self.init_pid):  # in case unshare could not
                with contextlib.suppress(ProcessLookupError):
                    os.kill(self.init_pid, signal.SIGKILL)


def _is_init(pid: int) -> bool:
    """Whether ``pid`` is still a host's init (not a pid reused since it ended)."""
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes() == b"sleep\0infinity\0"
    except OSError:
        return False


def _end(proc: subprocess.Popen[bytes]) -> None:
    if proc.poll() is None:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(5)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(5)


class Rig:
    """Hosts on one bridge; a context manager (the teardown runs however the block ends)."""

    def __init__(self, names: Sequence[str], directory: Path) -> None:
        reason = unavailable_reason()
        if reason is not None:
            raise RigUnavailable(reason)
        self.prefix = f"fpmh{secrets.token_hex(3)}"
        self.switch = f"{self.prefix}-sw"
        self.directory = directory
        self.hosts = {name: Host(self, name, i) for i, name in enumerate(names)}
        self._created: list[str] = []

    def __getitem__(self, name: str) -> Host:
        return self.hosts[name]

    def __enter__(self) -> Rig:
        try:
            try:
                _ip("netns", "add", self.switch)
            except RuntimeError as exc:
                raise RigUnavailable(f"cannot create network namespaces: {exc}") from None
            self._created.append(self.switch)
            _ip("-n", self.switch, "link", "add", "br0", "type", "bridge")
            _ip("-n", self.switch, "link", "set", "br0", "up")
            for host in self.hosts.values():
                self._created.append(host.netns)
                host.create()
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        for host in self.hosts.values():
            host.stop()
        for netns in reversed(self._created):
            # Deleting a namespace deletes its end of every veth pair, hence the pair.
            subprocess.run(["ip", "netns", "del", netns], capture_output=True, timeout=10)
        self._created.clear()

    def namespaces(self) -> list[str]:
        """The namespaces this rig created and has not deleted yet."""
        return list(self._created)
