"""characterdesign: computational design of actuated deformable characters.

Implements Skouras et al., "Computational Design of Actuated Deformable Characters",
ACM Trans. Graph. 32(4), 2013. See README.md for the workflow.

The main entry points are importable from the package (loaded on first use, so that
``import characterdesign`` stays light): :func:`load_model`, :func:`validate_model`,
:func:`design_model`, :func:`write_results`, :func:`build_problem` and :func:`solve`.
"""

__version__ = "0.3.26"

_ENTRY_POINTS = {
    "load_model": "io",
    "validate_model": "io",
    "design_model": "pipeline",
    "write_results": "pipeline",
    "build_problem": "problem",
    "solve": "solvers",
}

__all__ = ["__version__", *_ENTRY_POINTS]


def __getattr__(name):
    if name in _ENTRY_POINTS:
        import importlib

        value = getattr(importlib.import_module(f".{_ENTRY_POINTS[name]}", __name__), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(_ENTRY_POINTS))
