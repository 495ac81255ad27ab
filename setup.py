"""Builds rmw_faultplane (native/), the shared library native processes are faulted through.

Everything else is in pyproject.toml. The library is a setuptools Extension with a
build_ext of ours (see docs/architecture.md, "The native layer", for why not CMake): the
forwarding table is generated from the rmw headers it is compiled against, it is named
``librmw_faultplane.so`` (no Python ABI tag: it is not a Python module) and lands in
``faultplane_agent/native/``. Without the rmw headers (the first ``pip install`` of a
fresh environment, before the ROS wheels are in) it is skipped with a warning;
tools/bootstrap.sh builds it once they are installed.

It also builds ``faultplane_agent._fastpath`` (native/fastpath/), a CPython extension
holding a publisher's plan of the common stages in C (``faultplane_agent.fast_plan``),
and ``faultplane_agent._local_io`` (native/local_io/), the agent's end of the local
command socket in C (``faultplane_agent.local_commands``); they need no ROS headers.
Where one cannot be built (no compiler), the install goes on without it and the agent
runs the same code in Python.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from setuptools import Extension, setup
from setuptools.command.build_ext import build_ext

HERE = Path(__file__).resolve().parent
NATIVE = HERE / "native"
LIBRARY = "librmw_faultplane"
FASTPATH = "faultplane_agent._fastpath"
LOCAL_IO = "faultplane_agent._local_io"
# Optional: without them the agent runs the same code in Python.
OPTIONAL = (FASTPATH, LOCAL_IO)
# Header directories of the ROS packages the shim includes (<prefix>/include/<pkg>).
HEADER_PACKAGES = ("rmw", "rcutils", "rosidl_runtime_c", "rosidl_typesupport_interface",
                   "rosidl_dynamic_typesupport", "rosidl_typesupport_introspection_c")
WARNINGS = ["-Wall", "-Wextra", "-Werror"]
# FAULTPLANE_NATIVE_SANITIZE=1 builds the shim under AddressSanitizer and
# UndefinedBehaviorSanitizer (.ci/run's native step; faultplane_agent.native preloads
# the sanitizer runtime for it).
SANITIZE = ["-fsanitize=address,undefined", "-fno-omit-frame-pointer",
            "-fno-sanitize-recover=undefined"]


def ros_prefixes() -> list[Path]:
    """Where the rmw headers may be: this environment (the ROS wheels), then a sourced ROS."""
    prefixes = [Path(sys.prefix)]
    prefixes += [Path(p) for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]
    return prefixes


def find_prefix() -> Path | None:
    for prefix in ros_prefixes():
        if (prefix / "include" / "rmw" / "rmw" / "rmw.h").is_file() and \
                (prefix / "lib" / "librmw.so").is_file():
            return prefix
    return None


class BuildNative(build_ext):
    def get_ext_filename(self, fullname: str) -> str:
        if fullname.endswith(LIBRARY):
            return os.path.join(*fullname.split("."))[: -len(LIBRARY)] + LIBRARY + ".so"
        return str(super().get_ext_filename(fullname))

    def run(self) -> None:
        if find_prefix() is None and any(e.name.endswith(LIBRARY) for e in self.extensions):
            print(f"warning: faultplane: no rmw headers in {', '.join(map(str, ros_prefixes()))}"
                  f": {LIBRARY} not built (native processes cannot be faulted until "
                  f"`pip install -e .` runs again with the ROS wheels installed)",
                  file=sys.stderr)
            # Not built, so nothing of it for an (editable) install to copy.
            self.extensions = [e for e in self.extensions if not e.name.endswith(LIBRARY)]
        super().run()

    def build_extension(self, ext: Extension) -> None:
        if ext.name in OPTIONAL:
            try:
                super().build_extension(ext)
            except Exception as error:  # the agent's Python path stands in
                print(f"warning: faultplane: {ext.name} not built ({error}): the agent runs "
                      f"its Python path instead", file=sys.stderr)
            return
        prefix = find_prefix()
        assert prefix is not None  # run() leaves no extension to build without it
        generated = Path(self.build_temp) / "generated"
        subprocess.run([sys.executable, str(NATIVE / "generate_forwarding.py"),
                        str(prefix / "include"), str(prefix / "lib" / "librmw.so"),
                        str(generated)], check=True)
        ext.sources = [*ext.sources, str(generated / "fp_forward.c")]
        ext.include_dirs = [str(generated), str(NATIVE / "src"),
                            *(str(prefix / "include" / p) for p in HEADER_PACKAGES)]
        ext.library_dirs = [str(prefix / "lib")]
        ext.runtime_library_dirs = [str(prefix / "lib")]
        if os.environ.get("FAULTPLANE_NATIVE_SANITIZE") == "1":
            ext.extra_compile_args = [*ext.extra_compile_args, *SANITIZE]
            ext.extra_link_args = [*ext.extra_link_args, *SANITIZE]
        super().build_extension(ext)

    def get_export_symbols(self, ext: Extension) -> list[str]:
        return [] if ext.name.endswith(LIBRARY) else list(super().get_export_symbols(ext))


def native_sources() -> list[str]:
    return sorted(str(p.relative_to(HERE)) for p in (NATIVE / "src").glob("*.c"))


# Warnings are errors; every symbol is hidden but the rmw API and the fp_* test hooks.
setup(
    ext_modules=[Extension(
        FASTPATH,
        sources=["native/fastpath/fastpath.c", "native/src/fp_seeded.c"],
        include_dirs=["native/src"],
        # its fp_* calls bind here, not to the shim's copies when both are loaded
        extra_link_args=["-Wl,-Bsymbolic"],
        extra_compile_args=[*WARNINGS, "-std=gnu11", "-fvisibility=hidden", "-O2"],
    ), Extension(
        LOCAL_IO,
        sources=["native/local_io/local_io.c"],
        extra_compile_args=[*WARNINGS, "-std=gnu11", "-fvisibility=hidden", "-O2"],
    ), Extension(
        f"faultplane_agent.native.{LIBRARY}",
        sources=native_sources(),
        libraries=["rmw", "rcutils", "rosidl_runtime_c", "dl", "pthread", "m"],
        extra_compile_args=[*WARNINGS, "-std=gnu11", "-fvisibility=hidden", "-O2"],
    )],
    cmdclass={"build_ext": BuildNative},
)
