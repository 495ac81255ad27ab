"""The command line's argument checks, in-process (no coordinator, no exec, no Zenoh session).

Every user mistake is one line on stderr, exit status 2, and nothing started: ``os.execve``
and the status query are replaced by tripwires that fail the test if they are reached.
"""

from __future__ import annotations

import json
import os
import stat
from pathlib import Path
from typing import Any, NoReturn

import pytest

from faultplane import cli
from faultplane_agent.zenoh_link import check_endpoint


@pytest.fixture
def nothing_starts(monkeypatch: pytest.MonkeyPatch) -> None:
    def no_exec(*args: Any) -> NoReturn:
        pytest.fail(f"a mistake must not exec anything: os.execve{args[:2]}")

    def no_query(*args: Any, **kwargs: Any) -> NoReturn:
        pytest.fail("a mistake must not ask a coordinator anything")

    monkeypatch.setattr(os, "execve", no_exec)
    monkeypatch.setattr(cli, "fetch_status", no_query)
    for key in list(os.environ):
        if key.startswith("FAULTPLANE_"):
            monkeypatch.delenv(key)


@pytest.fixture
def secret_file(tmp_path: Path) -> str:
    path = tmp_path / "secret"
    path.write_text("00" * 32)
    path.chmod(0o600)
    return str(path)


def _mistake(argv: list[str], capsys: pytest.CaptureFixture[str]) -> str:
    status = cli.main(argv)
    err = capsys.readouterr().err
    assert status == 2, f"exit status {status} for {argv}; stderr: {err}"
    lines = err.strip().splitlines()
    assert len(lines) == 1, f"not one line for {argv}:\n{err}"
    assert lines[0].startswith("faultplane: error: "), lines[0]
    assert "Traceback" not in err
    return lines[0]


@pytest.mark.parametrize("endpoint, message", [
    ("tcp/127.0.0.1:99999", "port 99999"),
    ("tcp/127.0.0.1:0", "port 0"),
    ("tcp/127.0.0.1:-1", "port -1"),
    ("tcp/127.0.0.1:http", "port 'http'"),
    ("tcp/127.0.0.1", "no port"),
    ("tcp/:7447", "no host"),
    ("tcp/[::1:7447", "no port"),
    ("127.0.0.1:7447", "<protocol>/<address>"),
    ("carrier-pigeon/127.0.0.1:7447", "unknown protocol 'carrier-pigeon'"),
    ("unixsock-stream/", "no address"),
    ("", "<protocol>/<address>"),
])
@pytest.mark.parametrize("command", ["run", "status"])
def test_an_invalid_endpoint_is_refused(command: str, endpoint: str, message: str,
                                        secret_file: str, nothing_starts: None,
                                        capsys: pytest.CaptureFixture[str]) -> None:
    argv = [command, "--connect", endpoint, "--session", "s", "--secret-file", secret_file]
    if command == "run":
        argv += ["--", "true"]
    line = _mistake(argv, capsys)
    assert message in line and repr(endpoint) in line, line


def test_an_invalid_endpoint_in_a_session_file_names_the_file(
        tmp_path: Path, secret_file: str, nothing_starts: None,
        capsys: pytest.CaptureFixture[str]) -> None:
    session = tmp_path / "session.json"
    session.write_text(json.dumps({"endpoint": "tcp/127.0.0.1:70000", "session": "s",
                                   "secret_file": secret_file}))
    line = _mistake(["status", "--session-file", str(session)], capsys)
    assert "port 70000" in line and str(session) in line, line


@pytest.mark.parametrize("endpoint", [
    "tcp/127.0.0.1:7447", "tcp/localhost:1", "tls/robot.example.org:65535", "udp/[::1]:7447",
    "tcp/127.0.0.1:7447?prio=1", "tcp/127.0.0.1:7447#iface=lo", "unixsock-stream//tmp/zenoh.sock",
])
def test_valid_endpoints_pass(endpoint: str) -> None:
    assert check_endpoint(endpoint) == endpoint


@pytest.mark.parametrize("value, shown", [
    ("-inf", "got -inf"), ("inf", "got inf"), ("nan", "got nan"), ("-nan", "got nan"),
    ("0", "got 0"), ("-1", "got -1"), ("-1e3", "got -1000"), ("-.5", "got -0.5"),
    ("soon", "invalid float value: 'soon'"),
])
def test_a_bad_timeout_names_the_value(value: str, shown: str, secret_file: str,
                                       nothing_starts: None,
                                       capsys: pytest.CaptureFixture[str]) -> None:
    for argv in (["status", "--timeout", value], ["status", f"--timeout={value}"]):
        line = _mistake([*argv, "--connect", "tcp/127.0.0.1:7447", "--session", "s",
                         "--secret-file", secret_file], capsys)
        assert "--timeout" in line and shown in line, line


def test_a_negative_number_after_the_command_is_left_to_the_command(
        tmp_path: Path, secret_file: str, monkeypatch: pytest.MonkeyPatch) -> None:
    executed: list[list[str]] = []

    def fake_exec(path: str, argv: list[str], env: dict[str, str]) -> NoReturn:
        executed.append(list(argv))
        raise SystemExit(0)

    monkeypatch.setattr(os, "execve", fake_exec)
    with pytest.raises(SystemExit):
        cli.main(["run", "--connect", "tcp/127.0.0.1:7447", "--session", "s", "--secret-file",
                  secret_file, "--", "true", "--timeout", "-inf"])
    assert executed == [["true", "--timeout", "-inf"]]


def _script(path: Path, text: str = "#!/bin/sh\necho ran\n", mode: int = 0o644) -> str:
    path.write_text(text)
    path.chmod(mode)
    return str(path)


def test_run_mistakes_in_the_command(tmp_path: Path, secret_file: str, nothing_starts: None,
                                     monkeypatch: pytest.MonkeyPatch,
                                     capsys: pytest.CaptureFixture[str]) -> None:
    plain = _script(tmp_path / "plain.py", "print('hi')\n")
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    _script(bin_dir / "tool")
    monkeypatch.setenv("PATH", f"{bin_dir}{os.pathsep}{os.environ['PATH']}")
    cases = {
        plain: "is not executable",
        "tool": f"{bin_dir / 'tool'} is not executable",
        str(tmp_path / "missing.py"): "no such file",
        "no-such-command-anywhere": "command not found",
        str(tmp_path): "is a directory",
        _script(tmp_path / "lost.py", "#!/no/such/python\n", 0o755):
            "its interpreter /no/such/python does not exist",
        _script(tmp_path / "env.py", "#!/usr/bin/env no-such-python9\n", 0o755):
            "its interpreter no-such-python9 is not on PATH",
    }
    connection = ["--connect", "tcp/127.0.0.1:7447", "--session", "s", "--secret-file",
                  secret_file]
    for command, message in cases.items():
        line = _mistake(["run", *connection, "--", command, "arg"], capsys)
        assert message in line, f"{command}: {line}"
    if os.geteuid() != 0:  # root may execute anything with an x bit
        unreadable = _script(tmp_path / "unreadable.sh", mode=0o311)
        assert "not readable" in _mistake(["run", *connection, "--", unreadable], capsys)
    assert stat.S_IMODE(os.stat(plain).st_mode) == 0o644  # nothing was "fixed" behind our back


def test_an_exec_failure_is_one_line(tmp_path: Path, secret_file: str,
                                     monkeypatch: pytest.MonkeyPatch,
                                     capsys: pytest.CaptureFixture[str]) -> None:
    binary = _script(tmp_path / "noexec.bin", "\x7fELF garbage", 0o755)

    def failing_exec(path: str, argv: list[str], env: dict[str, str]) -> NoReturn:
        raise OSError(8, "Exec format error")

    monkeypatch.setattr(os, "execve", failing_exec)
    line = _mistake(["run", "--connect", "tcp/127.0.0.1:7447", "--session", "s",
                     "--secret-file", secret_file, "--", binary], capsys)
    assert f"cannot execute {binary}: Exec format error" in line, line


@pytest.mark.parametrize("content, message", [
    ("[1, 2]", "not a JSON object"),
    ("{", "cannot read session file"),
    ('{"endpoint": "tcp/127.0.0.1:7447", "session": "s"}', "no secret"),
    ('{"endpoint": "tcp/127.0.0.1:7447", "session": "s", "secret_file": "/nope"}',
     "secret file /nope does not exist"),
    ('{"endpoint": "tcp/127.0.0.1:7447", "session": "s", "secret_file": "SECRET", '
     '"environment": ["ROS_DOMAIN_ID"]}', "environment"),
    ('{"endpoint": "tcp/127.0.0.1:7447", "session": "s", "secret_file": "SECRET", '
     '"environment": {"ROS_DOMAIN_ID": 7}}', "environment"),
])
def test_a_broken_session_file_is_one_line(content: str, message: str, tmp_path: Path,
                                           secret_file: str, nothing_starts: None,
                                           capsys: pytest.CaptureFixture[str]) -> None:
    session = tmp_path / "session.json"
    session.write_text(content.replace("SECRET", secret_file))
    for argv in (["run", "--session-file", str(session), "--", "true"],
                 ["status", "--session-file", str(session)]):
        assert message in _mistake(argv, capsys)


def test_run_exports_the_session_files_environment(tmp_path: Path, secret_file: str,
                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    session = tmp_path / "session.json"
    session.write_text(json.dumps({
        "endpoint": "tcp/127.0.0.1:7447", "session": "s", "secret_file": secret_file,
        "environment": {"ROS_DOMAIN_ID": "42", "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST",
                        "FASTDDS_BUILTIN_TRANSPORTS": "UDPv4",
                        "AMENT_PREFIX_PATH": "/coordinator/prefix"}}))
    monkeypatch.setenv("ROS_DOMAIN_ID", "0")           # the shell's own: the run's wins
    monkeypatch.setenv("AMENT_PREFIX_PATH", "/opt/ros/jazzy")  # where packages are: kept
    executed: list[dict[str, str]] = []

    def fake_exec(path: str, argv: list[str], env: dict[str, str]) -> NoReturn:
        executed.append(dict(env))
        raise SystemExit(0)

    monkeypatch.setattr(os, "execve", fake_exec)
    with pytest.raises(SystemExit):
        cli.main(["run", "--session-file", str(session), "--", "true"])
    env = executed[0]
    assert env["ROS_DOMAIN_ID"] == "42"
    assert env["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST"
    assert env["FASTDDS_BUILTIN_TRANSPORTS"] == "UDPv4"
    assert env["AMENT_PREFIX_PATH"] == "/opt/ros/jazzy"
    assert env["FAULTPLANE_SESSION"] == "s"
    assert env["FAULTPLANE_SECRET_FILE"] == secret_file

