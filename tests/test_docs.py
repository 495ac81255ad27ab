"""Every code block of the README and docs/ is exercised, so the docs cannot drift.

- ``python`` blocks run, in order, in one process per document, inside a running
  Coordinator bound to ``coord`` whose graph holds the example talker (``/talker`` on
  ``/chatter``) and listener (``/listener``); blocks that define pytest tests
  (``def test_``) run under pytest instead, with the faultplane plugin. A document with a
  ``python setup`` block sets itself up: its blocks run as they are, from the
  repository root, and a ``coord`` they leave started is stopped at the end.
- ``sh`` blocks: every ``faultplane`` command line must parse, every other command must
  exist in the repository (or be a venv tool the set-up installs); the README's test
  command must be what ``.ci/run`` runs.
- ``json`` blocks must parse. ``text`` blocks are prose (signatures, outputs): not run.
"""

from __future__ import annotations

import json
import re
import shlex
import subprocess
import textwrap
from pathlib import Path

import pytest

from tests.helpers import PYTHON, ROOT

DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
FENCE = re.compile(r"^```(\w*)[^\n]*\n(.*?)^```", re.S | re.M)
KNOWN_LANGUAGES = {"python", "sh", "json", "text"}
VENV_TOOLS = {"ruff", "mypy", "pytest", "python", "pip", "faultplane"}

PREAMBLE = textwrap.dedent("""
    import sys, time
    import faultplane
    from faultplane import Coordinator
    with Coordinator() as coord:
        coord.spawn([sys.executable, "examples/nodes/talker.py"])
        coord.spawn([sys.executable, "examples/nodes/listener.py", "--out",
                     str(coord.run_dir / "listener.txt")])
        coord.wait_for(["/talker", "/listener"], timeout=60)
        namespace = dict(globals(), coord=coord)
        for number, block in enumerate(BLOCKS, 1):
            try:
                exec(compile(block, f"{DOC}: python block {number}", "exec"), namespace)
            except BaseException:
                print(f"--- {DOC}: python block {number} failed:\\n{block}", file=sys.stderr)
                raise
""")


SELF_SET_UP = textwrap.dedent("""
    import sys
    namespace = {"__name__": "__main__"}
    try:
        for number, block in enumerate(BLOCKS, 1):
            try:
                exec(compile(block, f"{DOC}: python block {number}", "exec"), namespace)
            except BaseException:
                print(f"--- {DOC}: python block {number} failed:\\n{block}", file=sys.stderr)
                raise
    finally:
        if "coord" in namespace:
            namespace["coord"].stop()
""")
SETUP_FENCE = re.compile(r"^```python setup$", re.M)


def blocks(path: Path) -> list[tuple[str, str]]:
    return [(m.group(1), m.group(2)) for m in FENCE.finditer(path.read_text())]


def test_every_block_has_a_known_language() -> None:
    for doc in DOCS:
        for language, _ in blocks(doc):
            assert language in KNOWN_LANGUAGES, f"{doc.name}: block of language {language!r}"


@pytest.mark.system
@pytest.mark.parametrize("doc", [d for d in DOCS if any(
    lang == "python" and "def test_" not in code for lang, code in blocks(d))],
    ids=lambda d: d.name)
def test_python_blocks_run(doc: Path) -> None:
    code = [c for lang, c in blocks(doc) if lang == "python" and "def test_" not in c]
    runner = SELF_SET_UP if SETUP_FENCE.search(doc.read_text()) else PREAMBLE
    script = f"BLOCKS = {code!r}\nDOC = {doc.name!r}\n{runner}"
    result = subprocess.run([PYTHON, "-c", script], cwd=ROOT, capture_output=True, text=True,
                            timeout=240)
    assert result.returncode == 0, result.stderr[-4000:]


@pytest.mark.system
@pytest.mark.parametrize("doc", [d for d in DOCS if any(
    lang == "python" and "def test_" in code for lang, code in blocks(d))],
    ids=lambda d: d.name)
def test_pytest_blocks_pass(doc: Path, tmp_path: Path) -> None:
    for number, code in enumerate(c for lang, c in blocks(doc)
                                  if lang == "python" and "def test_" in c):
        test_file = tmp_path / f"test_{doc.stem.lower()}_{number}.py"
        test_file.write_text(code)
        result = subprocess.run([PYTHON, "-m", "pytest", "-q", "-p", "no:cacheprovider",
                                 "--rootdir", str(tmp_path), str(test_file)], cwd=ROOT,
                                capture_output=True, text=True, timeout=300,
                                env=_env_with_root())
        assert result.returncode == 0, f"{doc.name} block {number}:\n{result.stdout[-4000:]}"


def _env_with_root() -> dict[str, str]:
    import os

    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")]).rstrip(
        os.pathsep)
    return env


def _commands(code: str) -> list[list[str]]:
    out = []
    for line in code.replace("\\\n", " ").splitlines():
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        for part in re.split(r"&&|\|\||;", line):
            if part.strip():
                out.append(shlex.split(part))
    return out


def test_shell_blocks_name_real_commands() -> None:
    from faultplane.cli import build_parser

    for doc in DOCS:
        for language, code in blocks(doc):
            if language != "sh":
                continue
            for argv in _commands(code):
                program = argv[0]
                if program == "faultplane" or program.endswith("/faultplane"):
                    build_parser().parse_args(argv[1:])  # raises on a stale command line
                elif program.startswith(("./", ".venv/bin/")):
                    target = ROOT / program
                    name = Path(program).name
                    assert target.exists() or (program.startswith(".venv/bin/")
                                               and name in VENV_TOOLS), (
                        f"{doc.name}: {program} does not exist")
                    if name in ("python", "python3") and len(argv) > 1 and \
                            not argv[1].startswith("-"):
                        assert (ROOT / argv[1]).exists(), f"{doc.name}: no {argv[1]}"
                else:
                    pytest.fail(f"{doc.name}: unknown command {program!r} in a sh block")


def test_readme_test_command_is_what_ci_runs() -> None:
    readme = (ROOT / "README.md").read_text()
    ci = (ROOT / ".ci" / "run").read_text()
    sh_blocks = [c.strip() for lang, c in blocks(ROOT / "README.md") if lang == "sh"]
    test_command = next(c for c in sh_blocks if "pytest" in c)
    assert test_command in ci.splitlines(), "README's test command differs from .ci/run"
    assert "examples/demo.py" in readme


def test_json_blocks_parse() -> None:
    for doc in DOCS:
        for language, code in blocks(doc):
            if language == "json":
                json.loads(code)
