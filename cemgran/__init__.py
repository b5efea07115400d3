"""cemgran: damage and elastic wave velocity in 2D cemented granular media.

For scripts and notebooks, the entry points of :mod:`cemgran.api` are here::

    import cemgran
    run = cemgran.run(cemgran.configure("small"), "runs/demo")
    cemgran.plot_curve(run)

Stages (one module each): :mod:`cemgran.packing`, :mod:`cemgran.meshing`,
:mod:`cemgran.loading` (FreeFEM), :mod:`cemgran.probing` (FreeFEM),
:mod:`cemgran.traces` and :mod:`cemgran.dvv` (measurement), :mod:`cemgran.damage`,
:mod:`cemgran.report`; shared pieces :mod:`cemgran.config`, :mod:`cemgran.store`,
:mod:`cemgran.freefem`, :mod:`cemgran.rundir`; orchestration :mod:`cemgran.pipeline` and
:mod:`cemgran.cli`. Importing the package imports none of them (nor matplotlib) until an
entry point is used.
"""

__version__ = "0.1.0"

_API = ("Run", "configure", "measure_pair", "open_run", "plot_curve", "plot_velocity", "run",
        "run_stage")
__all__ = ["__version__", *_API]


def __getattr__(name: str):
    if name in _API:
        from . import api

        return getattr(api, name)
    raise AttributeError(f"module 'cemgran' has no attribute {name!r}")
