"""faultplane installed as a user installs it: without the PyPI ROS wheels.

- A sourced ROS 2 Jazzy (``source /opt/ros/jazzy/setup.bash``) puts rclpy and the message
  packages on PYTHONPATH and their libraries on LD_LIBRARY_PATH; faultplane is then
  installed without its ``wheels`` extra. Emulated here: the packages of this venv, minus
  the PyPI wheels' metadata and the bootstrapper that re-execs Python, become an
  "/opt/ros/jazzy" on PYTHONPATH of a new venv where faultplane's wheel is installed.
- Ubuntu 24.04's Python is 3.12: faultplane installs there (if a 3.12 is on this machine,
  e.g. from pyenv), and a 3.12 child without faultplane's dependencies runs on with a
  one-line warning.

The wheel is built once per module from a copy of the tree (offline: no build isolation).
"""

from __future__ import annotations

import glob
import json
import os
import shutil
import subprocess
import sys
import sysconfig
import tarfile
import textwrap
from pathlib import Path

import pytest

from faultplane import Coordinator
from tests.helpers import FAULTPLANE, PYTHON, ROOT, node_script, shell_env

pytestmark = pytest.mark.system

SITE_PACKAGES = Path(sysconfig.get_paths()["purelib"])
PYTHON_BASE = str(Path(sys.base_prefix) / "bin" / f"python{sys.version_info[0]}."
                                                   f"{sys.version_info[1]}")


@pytest.fixture(scope="module")
def wheel(tmp_path_factory: pytest.TempPathFactory) -> Path:
    work = tmp_path_factory.mktemp("wheel")
    tree = work / "faultplane"
    tree.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(ROOT / name, tree / name)
    for package in ("coordinator", "agent"):
        shutil.copytree(ROOT / package, tree / package,
                        ignore=shutil.ignore_patterns("__pycache__"))
    subprocess.run([PYTHON, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation",
                    "--no-index", "-w", str(work / "dist"), str(tree)], check=True,
                   capture_output=True, timeout=300)
    (built,) = (work / "dist").glob("faultplane-*.whl")
    return built


def test_the_sdist_carries_the_native_sources_and_headers(tmp_path: Path) -> None:
    # From a copy of the tracked tree (the sdist's egg-info and build files stay there),
    # offline: setuptools' own sdist command, no build isolation.
    tree = tmp_path / "faultplane"
    tracked = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True,
                             check=True, timeout=60).stdout.split()
    for name in tracked:
        (tree / name).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(ROOT / name, tree / name, follow_symlinks=False)
    subprocess.run([PYTHON, "setup.py", "-q", "sdist", "-d", str(tmp_path / "dist")],
                   cwd=tree, check=True, capture_output=True, timeout=300)
    (sdist,) = (tmp_path / "dist").glob("faultplane-*.tar.gz")
    with tarfile.open(sdist) as archive:
        top = archive.getnames()[0].split("/")[0]
        carried = {name.removeprefix(top + "/") for name in archive.getnames()}
    # Everything the shim's and the fast path's builds read, and the C test nodes.
    needed = {name for name in tracked if name.startswith("native/")} | {"setup.py"}
    assert any(name.endswith(".h") for name in needed)
    assert not needed - carried, f"not in the sdist: {sorted(needed - carried)}"
    assert not {name for name in carried if name.endswith((".so", ".o"))}, "built files"


def sourced_ros(root: Path) -> dict[str, str]:
    """An "/opt/ros/jazzy" under ``root`` and the variables its setup.bash would export."""
    site = root / "lib" / "python3" / "site-packages"
    site.mkdir(parents=True)
    for entry in SITE_PACKAGES.iterdir():
        name = entry.name
        if name.endswith(".pth") or name.startswith(("__editable__", "faultplane",
                                                     "ros_wheels_bootstrapper")) or \
                (name.startswith("ros_") and name.endswith(".dist-info")):
            continue  # the PyPI wheels' metadata, and what only a pip install has
        (site / name).symlink_to(entry)
    libs = [str(Path(sys.prefix) / "lib"), *map(str, sorted(SITE_PACKAGES.glob("ros_*.libs")))]
    env = shell_env()
    env.pop("VIRTUAL_ENV", None)
    env.update({"PYTHONPATH": str(site), "LD_LIBRARY_PATH": os.pathsep.join(libs),
                "AMENT_PREFIX_PATH": sys.prefix})
    return env


def new_venv(python: str, directory: Path) -> Path:
    subprocess.run([python, "-m", "venv", "--without-pip", str(directory)], check=True,
                   timeout=120)
    return directory / "bin" / "python"


def pip_only(directory: Path) -> dict[str, str]:
    """PYTHONPATH with this venv's pip only (pure Python: it runs on any 3.x)."""
    directory.mkdir()
    (directory / "pip").symlink_to(SITE_PACKAGES / "pip")
    env = shell_env()
    env.pop("VIRTUAL_ENV", None)
    env["PYTHONPATH"] = str(directory)
    return env


RUN_A_GRAPH = textwrap.dedent("""
    import json, sys, time
    import faultplane, rclpy
    from faultplane import Coordinator, drop_messages

    with Coordinator() as coord:
        coord.spawn([sys.executable, sys.argv[1], "--name", "sourced_talker"])
        coord.wait_for(["/sourced_talker"], timeout=60)
        with drop_messages("/chatter", 1.0) as dropped:
            deadline = time.monotonic() + 30
            while dropped.read_counters().dropped < 20 and time.monotonic() < deadline:
                time.sleep(0.05)
        print(json.dumps({"faultplane": faultplane.__file__, "rclpy": rclpy.__file__,
                          "dropped": dropped.counters.dropped}))
""")


def test_with_a_sourced_ros_faultplane_needs_no_wheels(wheel: Path, tmp_path: Path) -> None:
    env = sourced_ros(tmp_path / "opt_ros_jazzy")
    python = str(new_venv(PYTHON_BASE, tmp_path / "venv"))
    subprocess.run([python, "-m", "pip", "install", "-q", "--no-deps", "--no-index",
                    str(wheel)], check=True, env=env, timeout=300)
    check = subprocess.run([python, "-m", "pip", "check"], capture_output=True, text=True,
                           env=env, timeout=120)
    assert check.returncode == 0, f"faultplane's requirements with a sourced ROS:\n" \
                                  f"{check.stdout}{check.stderr}"
    script = tmp_path / "graph.py"
    script.write_text(RUN_A_GRAPH)
    run = subprocess.run([python, str(script), node_script("talker.py")], capture_output=True,
                         text=True, env=env, cwd=tmp_path, timeout=240)
    assert run.returncode == 0, run.stderr[-4000:]
    result = json.loads(run.stdout.strip().splitlines()[-1])
    assert result["faultplane"].startswith(str(tmp_path / "venv")), result
    assert result["rclpy"].startswith(str(tmp_path / "opt_ros_jazzy")), result
    assert result["dropped"] >= 20, result


def test_without_rclpy_a_coordinator_says_how_to_get_it(tmp_path: Path) -> None:
    blocked = textwrap.dedent(f"""
        import sys
        sys.modules["rclpy"] = None  # as if neither sourced nor installed
        from faultplane import Coordinator
        coord = Coordinator(run_dir={str(tmp_path / 'run')!r})
        try:
            coord.start()
        finally:
            assert not coord.started
    """)
    result = subprocess.run([PYTHON, "-c", blocked], capture_output=True, text=True,
                            timeout=120)
    assert result.returncode != 0
    last = result.stderr.strip().splitlines()[-1]
    assert last.startswith("ImportError: faultplane needs rclpy"), result.stderr
    assert "source /opt/ros/jazzy/setup.bash" in last and "faultplane[wheels]" in last, last


def _python312() -> str | None:
    """A CPython 3.12 on this machine (PATH, or pyenv's versions), if any."""
    candidates = [shutil.which("python3.12"),
                  *sorted(glob.glob(os.path.expanduser("~/.pyenv/versions/3.12*/bin/python3.12")))]
    for candidate in candidates:
        if candidate and subprocess.run(
                [candidate, "-c", "import sys; assert sys.version_info[:2] == (3, 12)"],
                capture_output=True, timeout=60).returncode == 0:
            return candidate
    return None


PYTHON312 = _python312()


@pytest.mark.skipif(PYTHON312 is None, reason="no CPython 3.12 on this machine")
def test_python_3_12_installs_faultplane_and_its_children_run_on(wheel: Path,
                                                                  tmp_path: Path) -> None:
    assert PYTHON312 is not None
    python = str(new_venv(PYTHON312, tmp_path / "venv312"))
    env = pip_only(tmp_path / "pip_only")
    install = subprocess.run([python, "-m", "pip", "install", "-q", "--no-deps", "--no-index",
                              str(wheel)], capture_output=True, text=True, env=env,
                             timeout=300)
    assert install.returncode == 0, install.stderr
    # A sourced Jazzy's Python 3.12 without faultplane's dependencies, handed a run:
    with Coordinator(in_process_agent=False) as coord:
        run = subprocess.run([FAULTPLANE, "run", "--session-file",
                              str(coord.run_dir / "session.json"), "--", python, "-c",
                              "import faultplane_agent; print(faultplane_agent.__file__)"],
                             capture_output=True, text=True, env=shell_env(), timeout=120)
    assert run.returncode == 0, run.stderr
    assert run.stdout.startswith(str(tmp_path / "venv312")), run.stdout
    lines = run.stderr.strip().splitlines()
    assert len(lines) == 1 and "Python 3.12" in lines[0] and \
        "cannot import zenoh, wrapt" in lines[0], run.stderr
