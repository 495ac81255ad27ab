"""faultplane bootstrap: start an agent in this interpreter, if it was handed a run.

Placed first on a child's PYTHONPATH by the coordinator (or ``faultplane run``). Standard
library only, and it never raises: it chains to the next ``sitecustomize`` on the path
(Debian and Ubuntu ship one), then does nothing at all unless FAULTPLANE_SESSION and
FAULTPLANE_ENDPOINT are set. Interpreters started with -I, -E or -S get no agent.

A process that was handed a run but cannot have an agent (a Python without faultplane's
dependencies or too old for it, an import that fails) says so in one line on stderr and
runs on without one: never a traceback, never an exception into the host program.
"""


def _faultplane_chain(here):
    # Only the first sitecustomize on sys.path runs: import the next one ourselves.
    import os
    import sys

    ours = sys.modules.pop("sitecustomize", None)
    saved = list(sys.path)
    sys.path[:] = [p for p in sys.path if os.path.abspath(p or os.curdir) != here]
    try:
        import sitecustomize  # noqa: F401  (the next one, if any)
    except ModuleNotFoundError as exc:
        if exc.name != "sitecustomize":
            raise
    finally:
        sys.path[:] = saved
        if ours is not None:
            sys.modules["sitecustomize"] = ours


def _faultplane_start(here):
    import os
    import sys

    if not (os.environ.get("FAULTPLANE_SESSION") and os.environ.get("FAULTPLANE_ENDPOINT")):
        return
    if os.environ.get("FAULTPLANE_DISABLE"):
        return
    # This file runs in whatever Python a child is: older ones must be told, not crash.
    if sys.version_info < (3, 11):  # noqa: UP036
        raise RuntimeError("faultplane needs Python 3.11 or newer")
    try:
        import faultplane_agent  # noqa: F401
    except ImportError:
        # Not installed for this interpreter's path (e.g. a source checkout): load the
        # package from beside this directory.
        import importlib.util

        package_dir = os.path.dirname(here)
        spec = importlib.util.spec_from_file_location(
            "faultplane_agent", os.path.join(package_dir, "__init__.py"),
            submodule_search_locations=[package_dir])
        if spec is None or spec.loader is None:
            raise ImportError(f"faultplane_agent is neither installed nor in {package_dir}") \
                from None
        module = importlib.util.module_from_spec(spec)
        sys.modules["faultplane_agent"] = module
        try:
            spec.loader.exec_module(module)
        except BaseException:
            del sys.modules["faultplane_agent"]
            raise
    # It checks the agent's own dependencies and says in one line what is missing.
    from faultplane_agent.runtime import start_from_environment

    start_from_environment()


def _faultplane_warn(message):
    import sys

    try:
        sys.stderr.write("faultplane: " + message + "\n")
        sys.stderr.flush()
    except Exception:  # no usable stderr: stay silent rather than break the host
        pass


def _faultplane_bootstrap():
    import os
    import sys

    here = os.path.dirname(os.path.abspath(__file__))
    version = f"{sys.version_info[0]}.{sys.version_info[1]}"
    steps = ((_faultplane_chain, "the next sitecustomize on the path failed"),
             (_faultplane_start, f"no agent in this process ({sys.executable}, Python "
                                 f"{version})"))
    for step, what in steps:
        try:
            step(here)
        except Exception as exc:  # never let the bootstrap break the host program
            reason = " ".join(str(exc).split()) or type(exc).__name__
            _faultplane_warn(f"{what}: {type(exc).__name__}: {reason}")
            if os.environ.get("FAULTPLANE_LOG_LEVEL", "").upper() == "DEBUG":
                import traceback

                traceback.print_exc()


_faultplane_bootstrap()
