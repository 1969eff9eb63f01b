"""Aerodynamic databases: breakpoint grids, build, exports, readers, priors.

    from tunnelsid.database import build_database, export
    db = build_database([model_CL, model_Cm], "GRID.toml")
    export(db, "jsbsim", "aero.xml")

Names are imported lazily so that ``tunnelsid --help`` stays fast.
"""

from __future__ import annotations

import importlib
from typing import Any

_API = {
    "Grid": "grid",
    "load_grid": "grid",
    "build_database": "build",
    "plan_database": "build",
    "write_database": "build",
    "load_model": "build",
    "export": "exports",
    "open_database": "exports",
    "interpolate": "exports",
    "tidy_frame": "exports",
    "write_tidy_csv": "exports",
    "jsbsim_aerodynamics_xml": "jsbsim",
    "write_jsbsim_aero": "jsbsim",
    "write_jsbsim_aircraft": "jsbsim",
    "read_jsbsim_aero": "jsbsim",
    "JSBSimAero": "jsbsim",
    "TablePrior": "prior",
    "IncrementModel": "prior",
    "load_prior": "prior",
    "fit_increment": "prior",
}

__all__ = sorted(_API)


def __getattr__(name: str) -> Any:
    if name in _API:
        module = importlib.import_module(f".{_API[name]}", __name__)
        return getattr(module, name)
    raise AttributeError(f"module 'tunnelsid.database' has no attribute {name!r}")
