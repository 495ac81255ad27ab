"""faultplane bootstrap: start an agent in this interpreter, if it was handed a run.

Placed first on a child's PYTHONPATH by the coordinator (or ``faultplane run``). Standard
library only, and it never raises: it chains to the next ``sitecustomize`` on the path
(Debian and Ubuntu ship one), then does nothing at all unless FAULTPLANE_SESSION and
FAULTPLANE_ENDPOINT are set. Interpreters started with -I, -E or -S get no agent.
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
            return
        module = importlib.util.module_from_spec(spec)
        sys.modules["faultplane_agent"] = module
        spec.loader.exec_module(module)
    from faultplane_agent.runtime import start_from_environment

    start_from_environment()


def _faultplane_bootstrap():
    import os
    import sys

    here = os.path.dirname(os.path.abspath(__file__))
    for step in (_faultplane_chain, _faultplane_start):
        try:
            step(here)
        except Exception as exc:  # never let the bootstrap break the host program
            if os.environ.get("FAULTPLANE_LOG_LEVEL"):
                sys.stderr.write(f"[faultplane] bootstrap step {step.__name__} failed: {exc!r}\n")


_faultplane_bootstrap()
