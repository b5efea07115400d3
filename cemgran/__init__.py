"""cemgran: damage and elastic wave velocity in 2D cemented granular media.

Stages (one module each): :mod:`cemgran.packing`, :mod:`cemgran.meshing`,
:mod:`cemgran.loading` (FreeFEM), :mod:`cemgran.probing` (FreeFEM),
:mod:`cemgran.traces` and :mod:`cemgran.dvv` (measurement), :mod:`cemgran.damage`,
:mod:`cemgran.report`; shared pieces :mod:`cemgran.config`, :mod:`cemgran.store`,
:mod:`cemgran.freefem`; orchestration :mod:`cemgran.pipeline` and :mod:`cemgran.cli`.
"""

__version__ = "0.1.0"
