"""Bad input of the several-hosts API: host names, router options, the host and router
commands (no rig needed: each is refused before anything starts)."""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest

from faultplane import Coordinator
from tests.helpers import FAULTPLANE, shell_env


def test_router_and_listen_exclude_each_other() -> None:
    with pytest.raises(ValueError, match="router and listen exclude each other"):
        Coordinator(router="tcp/127.0.0.1:7447", listen="tcp/127.0.0.1:7448")


def test_an_invalid_router_endpoint_is_refused_at_the_call() -> None:
    with pytest.raises(ValueError, match="invalid router endpoint 'tcp/nowhere'"):
        Coordinator(router="tcp/nowhere")


@pytest.mark.system
def test_spawn_on_an_invalid_host_name_starts_nothing() -> None:
    with Coordinator(in_process_agent=False) as coord:
        with pytest.raises(ValueError, match="invalid host name 'two words'"):
            coord.spawn(["true"], host="two words")
        assert coord.children() == []


def run(*argv: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([FAULTPLANE, *argv], capture_output=True, text=True, timeout=60,
                          env=shell_env())


def test_host_command_mistakes_are_one_line(tmp_path: Path) -> None:
    secret = tmp_path / "secret"
    secret.write_text("00" * 32)
    cases = [
        (["host", "--session", "s", "--secret-file", str(secret)], "no coordinator endpoint"),
        (["host", "--connect", "tcp/127.0.0.1:7447", "--session", "s", "--secret-file",
          str(secret), "--name", "a/b"], "--name: invalid host name 'a/b'"),
        (["router", "--listen", "tcp/127.0.0.1:7447", "--auth-file", str(tmp_path / "no")],
         "auth file"),
        (["router", "--listen", "tcp/127.0.0.1:99999", "--auth-file", str(secret)],
         "not within 1..65535"),
        (["router", "--auth-file", str(secret)], "--listen"),
    ]
    for argv, message in cases:
        result = run(*argv)
        assert result.returncode == 2, (argv, result.stderr)
        assert message in result.stderr and len(result.stderr.strip().splitlines()) == 1, \
            result.stderr
