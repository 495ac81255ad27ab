"""Every code block of the README and docs/ runs the way a reader would run it.

A reader copies one block into a fresh interpreter or shell, in the repository's root,
with the venv activated, after what the document says comes first, and nothing else:

- ``python`` blocks: each in a fresh interpreter (cwd: the repository root, an
  environment without the variables a coordinator exports), after the document's setup
  block (the python block right after a ``<!-- setup -->`` line) and followed by its
  teardown block (after ``<!-- teardown -->``), when it has them. Blocks that define
  pytest tests (``def test_``) are saved as a test file (in a temporary directory) and
  run with ``python -m pytest FILE`` from the root.
- ``sh`` blocks: each through ``bash -e`` in the root, after ``. .venv/bin/activate``.
  Where a block uses ``$RUN`` it is the run directory of a running coordinator (the
  example talker and listener up), ``$CAPTURE`` a capture file that coordinator
  recorded (a seeded drop on ``/chatter``): the documents say so where they use them. A
  block starting with ``./tools/bootstrap.sh &&`` runs the rest: the venv this test runs
  in is what the bootstrap set up. Every ``faultplane`` command line must also parse,
  and every other command must exist.
- a block right after ``<!-- not-run: REASON -->`` is not run (a python one must still
  compile); every other python and sh block runs.
- ``json`` blocks must parse. ``text`` blocks are prose (signatures, outputs).
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
import textwrap
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import psutil
import pytest

from tests.helpers import PYTHON, ROOT, wait_until

DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
FENCE = re.compile(r"^```(\w*)[^\n]*\n(.*?)^```", re.S | re.M)
MARKER = re.compile(r"^<!--\s*(.*?)\s*-->$")
KNOWN_LANGUAGES = {"python", "sh", "json", "text"}
VENV_TOOLS = {"ruff", "mypy", "pytest", "python", "python3", "pip", "faultplane"}
SHELL_BUILTINS = {"export", "kill", "wait", "cd", ".", "source", "echo", "test", "["}
BOOTSTRAP = "./tools/bootstrap.sh &&"
ACTIVATE = Path(sys.prefix) / "bin" / "activate"
# What a coordinator exports into its process, and pytest's own: not in a fresh shell.
NOT_FRESH = ("FAULTPLANE_", "ROS_", "FASTDDS_", "RMW_", "AMENT_", "PYTEST_", "PYTHONPATH",
             "VIRTUAL_ENV")
BLOCK_TIMEOUT_S = 300


@dataclass(frozen=True)
class Block:
    doc: Path
    line: int  # of the opening fence
    language: str
    code: str
    marker: str | None  # "setup", "teardown", "not-run: why", or another comment

    @property
    def where(self) -> str:
        return f"{self.doc.name}:{self.line}"

    @property
    def not_run(self) -> bool:
        return self.marker is not None and self.marker.startswith("not-run")

    @property
    def is_pytest(self) -> bool:
        return self.language == "python" and "def test_" in self.code


def blocks(doc: Path) -> list[Block]:
    text = doc.read_text()
    out = []
    for match in FENCE.finditer(text):
        before = [line for line in text[:match.start()].splitlines() if line.strip()]
        comment = MARKER.match(before[-1].strip()) if before else None
        out.append(Block(doc, text.count("\n", 0, match.start()) + 1, match.group(1),
                         match.group(2), comment.group(1) if comment else None))
    return out


def _special(doc: Path, marker: str) -> Block | None:
    return next((b for b in blocks(doc) if b.marker == marker), None)


def _runnable(language: str, *, pytest_blocks: bool = False) -> list[Block]:
    return [b for doc in DOCS for b in blocks(doc)
            if b.language == language and not b.not_run and b.marker not in ("setup",
                                                                               "teardown")
            and b.is_pytest == pytest_blocks]


def fresh_env() -> dict[str, str]:
    return {k: v for k, v in os.environ.items() if not k.startswith(NOT_FRESH)}


def _kill_tree(process: subprocess.Popen[str]) -> None:
    try:
        children = psutil.Process(process.pid).children(recursive=True)
    except psutil.NoSuchProcess:
        children = []
    for proc in children:
        with contextlib.suppress(psutil.NoSuchProcess):
            proc.kill()
    process.kill()


def run_reader_process(argv: list[str], *, env: dict[str, str], what: str,
                       new_session: bool = False) -> subprocess.CompletedProcess[str]:
    """Run ``argv`` in the repository root; on a timeout kill it and what it started."""
    process = subprocess.Popen(argv, cwd=ROOT, env=env, stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True,
                               start_new_session=new_session)
    try:
        stdout, stderr = process.communicate(timeout=BLOCK_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        _kill_tree(process)
        stdout, stderr = process.communicate()
        pytest.fail(f"{what} did not finish in {BLOCK_TIMEOUT_S} s:\n{stderr[-3000:]}")
    finally:
        if new_session:  # what a shell block left running in the background
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(process.pid, signal.SIGKILL)
    return subprocess.CompletedProcess(argv, process.returncode, stdout, stderr)


# ---------------------------------------------------------------------- the markdown


def test_every_block_has_a_known_language_and_marker() -> None:
    for doc in DOCS:
        found = blocks(doc)
        for block in found:
            assert block.language in KNOWN_LANGUAGES, (
                f"{block.where}: block of language {block.language!r}")
            if block.marker is None:
                continue
            assert block.marker in ("setup", "teardown") or re.fullmatch(
                r"not-run: \S.*", block.marker), (
                f"{block.where}: unknown marker <!-- {block.marker} --> (setup, teardown, "
                f"not-run: REASON)")
            if block.marker in ("setup", "teardown"):
                assert block.language == "python", f"{block.where}: a {block.marker} " \
                                                   f"block must be python"
        for name in ("setup", "teardown"):
            assert sum(b.marker == name for b in found) <= 1, f"{doc.name}: several {name}"
        setup = _special(doc, "setup")
        if setup is not None:
            python = [b for b in found if b.language == "python" and not b.is_pytest]
            assert python[0] == setup, (
                f"{doc.name}: the setup block must come before every other python block")
            assert "start()" not in setup.code or _special(doc, "teardown") is not None, (
                f"{doc.name}: a setup that starts a coordinator needs a teardown")


def test_blocks_that_are_not_run_compile() -> None:
    for doc in DOCS:
        for block in blocks(doc):
            if block.language == "python" and block.not_run:
                compile(block.code, block.where, "exec")


def test_json_blocks_parse() -> None:
    for doc in DOCS:
        for block in blocks(doc):
            if block.language == "json":
                json.loads(block.code)


# ---------------------------------------------------------------------- python blocks


RUNNER = textwrap.dedent("""
    import sys
    SETUP, BLOCK, TEARDOWN, WHERE = sys.argv[1:5]
    namespace = {"__name__": "__main__"}
    def run(code, name):
        exec(compile(code, name, "exec"), namespace)
    try:
        if SETUP:
            run(SETUP, WHERE + " (the document's setup)")
        run(BLOCK, WHERE)
    finally:
        if TEARDOWN:
            run(TEARDOWN, WHERE + " (the document's teardown)")
""")


@pytest.mark.system
@pytest.mark.docs
@pytest.mark.parametrize("block", _runnable("python"), ids=lambda b: b.where)
def test_python_block_runs_in_a_fresh_interpreter(block: Block) -> None:
    setup, teardown = _special(block.doc, "setup"), _special(block.doc, "teardown")
    result = run_reader_process(
        [PYTHON, "-c", RUNNER, setup.code if setup else "", block.code,
         teardown.code if teardown else "", block.where], env=fresh_env(), what=block.where)
    assert result.returncode == 0, f"{block.where} failed:\n{result.stderr[-4000:]}"


@pytest.mark.system
@pytest.mark.parametrize("block", _runnable("python", pytest_blocks=True),
                         ids=lambda b: b.where)
def test_pytest_block_passes(block: Block, tmp_path: Path) -> None:
    test_file = tmp_path / f"test_{block.doc.stem.lower()}_{block.line}.py"
    test_file.write_text(block.code)
    result = run_reader_process([PYTHON, "-m", "pytest", "-q", "-p", "no:cacheprovider",
                                 str(test_file)], env=fresh_env(), what=block.where)
    assert result.returncode == 0, f"{block.where}:\n{result.stdout[-4000:]}"


# ---------------------------------------------------------------------- shell blocks


def _commands(code: str) -> list[list[str]]:
    """The simple commands of a shell block (split at ``&& || ; | &`` and parentheses,
    outside quotes), without comments and leading ``VAR=value`` assignments."""
    out = []
    for line in code.replace("\\\n", " ").splitlines():
        lexer = shlex.shlex(line, posix=True, punctuation_chars=True)
        lexer.commenters = "#"
        argv: list[str] = []
        for token in [*lexer, ";"]:
            if set(token) <= set("&|;()"):
                while argv and re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*=.*", argv[0]):
                    argv = argv[1:]
                if argv:
                    out.append(argv)
                argv = []
            else:
                argv.append(token)
    return out


def test_shell_blocks_name_real_commands() -> None:
    from faultplane.cli import build_parser

    for doc in DOCS:
        for block in blocks(doc):
            if block.language != "sh":
                continue
            for argv in _commands(block.code):
                program = argv[0]
                if program == "faultplane" or program.endswith("/faultplane"):
                    build_parser().parse_args(argv[1:])  # raises on a stale command line
                elif program.startswith(("./", ".venv/bin/")):
                    target = ROOT / program
                    name = Path(program).name
                    assert target.exists() or (program.startswith(".venv/bin/")
                                               and name in VENV_TOOLS), (
                        f"{block.where}: {program} does not exist")
                    if name in ("python", "python3") and len(argv) > 1 and \
                            not argv[1].startswith("-"):
                        assert (ROOT / argv[1]).exists(), f"{block.where}: no {argv[1]}"
                elif program in VENV_TOOLS or program in SHELL_BUILTINS:
                    continue  # the venv is activated
                else:
                    pytest.fail(f"{block.where}: unknown command {program!r} in a sh block")


@pytest.fixture(scope="module")
def running_run(faultplane_module: object, tmp_path_factory: pytest.TempPathFactory
                ) -> Iterator[dict[str, str]]:
    """``RUN`` and ``CAPTURE`` for the shell blocks: a coordinator with the talker and
    the listener up, and a capture it recorded."""
    from faultplane import Coordinator, drop_messages, mcap_capture

    coord = faultplane_module
    assert isinstance(coord, Coordinator)
    coord.spawn([PYTHON, "examples/nodes/talker.py"], cwd=ROOT)
    coord.spawn([PYTHON, "examples/nodes/listener.py", "--out",
                 str(coord.run_dir / "listener.txt")], cwd=ROOT)
    coord.wait_for(["/talker", "/listener"], timeout=60)
    capture = tmp_path_factory.mktemp("docs-capture") / "chatter.mcap"
    with mcap_capture(capture, topics=["/chatter"]) as cap, \
            drop_messages("/chatter", 0.3, seed=7):
        wait_until(lambda: cap.count("/chatter") >= 20, 30, "20 recorded /chatter messages")
    yield {"RUN": str(coord.run_dir), "CAPTURE": str(capture)}


@pytest.mark.system
@pytest.mark.parametrize("block", _runnable("sh"), ids=lambda b: b.where)
def test_shell_block_runs(block: Block, request: pytest.FixtureRequest) -> None:
    code = block.code
    if code.startswith(BOOTSTRAP):
        code = code[len(BOOTSTRAP):].lstrip()
    env = fresh_env()
    if "$RUN" in code or "$CAPTURE" in code:
        env.update(request.getfixturevalue("running_run"))
    runs = ROOT / "faultplane-runs"  # where examples/demo.py writes by default
    runs_before = set(runs.iterdir()) if runs.is_dir() else set()
    try:
        result = run_reader_process(["bash", "-e", "-o", "pipefail", "-c",
                                     f". {shlex.quote(str(ACTIVATE))}\n{code}"], env=env,
                                    what=block.where, new_session=True)
    finally:
        for new in (set(runs.iterdir()) if runs.is_dir() else set()) - runs_before:
            shutil.rmtree(new, ignore_errors=True)
    assert result.returncode == 0, (
        f"{block.where} exited {result.returncode}:\n{result.stdout[-2000:]}\n"
        f"{result.stderr[-3000:]}")


def test_readme_commands_are_what_ci_runs() -> None:
    ci = (ROOT / ".ci" / "run").read_text().splitlines()
    sh_blocks = [b.code.strip() for b in blocks(ROOT / "README.md") if b.language == "sh"]
    test_command = next(c for c in sh_blocks if "pytest" in c)
    assert test_command in ci, "README's test command differs from .ci/run"
    demo_command = next(c for c in sh_blocks if "examples/demo.py" in c)
    # After the test command's bootstrap, the demo step runs the rest of the command.
    assert demo_command.removeprefix(BOOTSTRAP).lstrip() in ci, (
        "README's demo command is not a .ci/run step")
