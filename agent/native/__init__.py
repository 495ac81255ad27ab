"""Where rmw_faultplane is and the environment a native process needs to run on it.

stdlib only: the coordinator imports it to give native children their environment
(``Coordinator.env(native=True)``), the tests to compile their C nodes. The library is
built by ``pip install -e .`` (setup.py) into this directory.
"""

from __future__ import annotations

import glob
import os
import shutil
import subprocess
import sys
import sysconfig
from collections.abc import Mapping, Sequence
from pathlib import Path

LIBRARY_NAME = "librmw_faultplane.so"
# The rmw implementation the shim forwards to (librmw_<name>.so); rmw_fastrtps_cpp if unset.
ENV_DELEGATE = "FAULTPLANE_RMW_DELEGATE"
DEFAULT_DELEGATE = "rmw_fastrtps_cpp"
# The relay's Unix socket (faultplane_agent.relay): set, the shim connects to it at rcl
# init and is its process's agent; unset, the shim only forwards.
ENV_SOCKET = "FAULTPLANE_NATIVE_SOCKET"
# "1": the shim (and the C nodes compile_c_node builds) run under AddressSanitizer and
# UndefinedBehaviorSanitizer; set it when building (setup.py) and when running.
ENV_SANITIZE = "FAULTPLANE_NATIVE_SANITIZE"
SANITIZE_FLAGS = ("-fsanitize=address,undefined", "-fno-omit-frame-pointer",
                  "-fno-sanitize-recover=undefined")
SANITIZED_CXX_RUNTIME = "libstdc++.so.6"
# Leaks are Python's and the middleware's at exit, not the shim's: not reported.
SANITIZER_OPTIONS = {"ASAN_OPTIONS": "detect_leaks=0:abort_on_error=1",
                     "UBSAN_OPTIONS": "print_stacktrace=1:halt_on_error=1"}
# The ROS packages whose headers a C node on rcl includes (<prefix>/include/<package>).
C_NODE_HEADER_PACKAGES = (
    "rcl", "rcutils", "rmw", "rcl_yaml_param_parser", "rosidl_runtime_c",
    "rosidl_typesupport_interface", "rosidl_dynamic_typesupport", "type_description_interfaces",
    "service_msgs", "builtin_interfaces", "std_msgs", "sensor_msgs", "rcl_interfaces",
    "rcl_logging_interface",
)


class NativeLayerError(RuntimeError):
    """rmw_faultplane cannot be used here (not built, or no ROS libraries to run it on)."""


def library_path() -> Path:
    """The built shim; NativeLayerError saying how to build it when it is missing."""
    path = Path(__file__).resolve().parent / LIBRARY_NAME
    if not path.is_file():
        raise NativeLayerError(
            f"rmw_faultplane is not built ({path} is missing): it is built by `pip install -e .` "
            f"once the ROS wheels (or a sourced ROS 2) provide the rmw headers; "
            f"./tools/bootstrap.sh does both")
    return path


def ros_prefix() -> Path:
    """The prefix holding the ROS libraries: this environment's (the wheels) or a sourced one."""
    candidates = [sys.prefix, *os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep)]
    for prefix in candidates:
        if prefix and (Path(prefix) / "lib" / "librcl.so").is_file():
            return Path(prefix)
    raise NativeLayerError(f"no ROS 2 libraries (lib/librcl.so) under {sys.prefix} or "
                           f"AMENT_PREFIX_PATH: install faultplane's `wheels` extra or "
                           f"source ROS 2")


def vendored_library_dirs() -> list[str]:
    """The wheels' vendored libraries (``site-packages/ros_*.libs``)."""
    site = sysconfig.get_paths()["purelib"]
    return sorted(glob.glob(os.path.join(site, "ros_*.libs")))


def python_library() -> str | None:
    """libpython, which the wheels' C libraries need (rmw_dds_common links its Python type
    support); None when this Python has no shared library."""
    name = sysconfig.get_config_var("INSTSONAME")
    libdir = sysconfig.get_config_var("LIBDIR")
    if not name or not libdir or ".so" not in str(name):
        return None
    path = Path(str(libdir)) / str(name)
    return str(path) if path.is_file() else None


def sanitizing(base: Mapping[str, str] | None = None) -> bool:
    """Whether the native layer runs under the sanitizers (``FAULTPLANE_NATIVE_SANITIZE``)."""
    return (os.environ if base is None else base).get(ENV_SANITIZE) == "1"


def sanitizer_runtime() -> str:
    """The AddressSanitizer runtime the compiler links (preloaded first when sanitizing)."""
    compiler = shutil.which(os.environ.get("CC", "cc")) or "cc"
    done = subprocess.run([compiler, "-print-file-name=libasan.so"], capture_output=True,
                          text=True, check=False)
    path = done.stdout.strip()
    if done.returncode != 0 or not os.path.isabs(path):
        raise NativeLayerError(f"{ENV_SANITIZE}=1 but the compiler has no libasan.so")
    return path


def _joined(first: list[str], existing: str | None, sep: str) -> str:
    parts = [*first, *(p for p in (existing or "").split(sep) if p and p not in first)]
    return sep.join(parts)


def runtime_environment(base: Mapping[str, str]) -> dict[str, str]:
    """The variables that put a process (C, C++ or Python) on rmw_faultplane.

    ``LD_LIBRARY_PATH`` over the ROS libraries and the wheels' vendored ones, and
    ``LD_PRELOAD`` of libpython (what the wheels' C path needs) and of the shim, whose
    rmw functions then come before those of the middleware rcl is linked to.
    """
    library = str(library_path())
    libdirs = [str(ros_prefix() / "lib"), *vendored_library_dirs()]
    preload = [p for p in (python_library(), library) if p]
    env = {"LD_LIBRARY_PATH": _joined(libdirs, base.get("LD_LIBRARY_PATH"), os.pathsep)}
    if sanitizing(base):
        # The sanitizer's runtime first of all, then libstdc++: ASan resolves the
        # __cxa_throw it intercepts at its start (Fast DDS throws, Python has no C++).
        preload[:0] = [sanitizer_runtime(), SANITIZED_CXX_RUNTIME]
        env.update({k: base.get(k) or v for k, v in SANITIZER_OPTIONS.items()})
    env["LD_PRELOAD"] = _joined(preload, base.get("LD_PRELOAD"), " ")
    return env


def compile_c_node(source: str | os.PathLike[str], output: str | os.PathLike[str],
                   libraries: Sequence[str] = ("std_msgs",)) -> Path:
    """Compile a C node on rcl against this environment's ROS (the system compiler, ``cc``).

    ``libraries``: the message packages it uses (their C type support is linked). Linked
    with ``--allow-shlib-undefined``: the wheels' libraries refer to libpython, which the
    native environment preloads (:func:`runtime_environment`). NativeLayerError with the
    compiler's output when it fails.
    """
    compiler = shutil.which(os.environ.get("CC", "cc"))
    if compiler is None:
        raise NativeLayerError("no C compiler (cc) on PATH: ./tools/bootstrap.sh installs gcc")
    prefix = ros_prefix()
    include = prefix / "include"
    packages = [*C_NODE_HEADER_PACKAGES, *libraries]
    sanitize = list(SANITIZE_FLAGS) if sanitizing() else []
    argv = [compiler, "-Wall", "-Wextra", "-Werror", "-O1", *sanitize, "-o", str(output),
            str(source),
            *(f"-I{include / p}" for p in dict.fromkeys(packages)),
            f"-L{prefix / 'lib'}", "-lrcl", "-lrcutils", "-lrmw", "-lrosidl_runtime_c",
            *(f"-l{p}__rosidl_{part}" for p in libraries
              for part in ("generator_c", "typesupport_c")),
            "-Wl,--allow-shlib-undefined"]
    done = subprocess.run(argv, capture_output=True, text=True, check=False)
    if done.returncode != 0:
        raise NativeLayerError(f"cannot compile {source}:\n{done.stderr.strip()}")
    return Path(output)
