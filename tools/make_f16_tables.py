"""Generate tunnelsid/resources/f16_aero.json from NASA's F16_aero.dml (run once).

    python tools/make_f16_tables.py [../shared/data/F16_aero.dml]

Reads the DAVE-ML file with tunnelsid's reader and keeps what tunnelsid.rig.f16 needs: the
breakpoints, the 18 tables (axes renamed to tunnelsid's names: el -> de, ail -> da,
rdr -> dr, absbeta stays |beta|) and the constants of the MathML build-up, taken from the
file's own ``cn`` elements and ``initialValue`` attributes. Before writing, it checks that
tunnelsid.rig.f16 evaluated on the new tables reproduces all 16 check cases of the file.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from tunnelsid.database.daveml import read_daveml  # noqa: E402

DEFAULT_DML = REPO.parent / "shared" / "data" / "F16_aero.dml"
OUT = REPO / "tunnelsid" / "resources" / "f16_aero.json"

#: DML independent variable -> tunnelsid name.
AXIS_NAMES = {"alpha": "alpha", "beta": "beta", "absbeta": "absbeta", "el": "de"}
#: DML table output varID -> key in the JSON.
TABLES = {
    "cxt": "CX0",
    "czt": "CZ0",
    "cmt": "Cm0",
    "absCl0": "Cl0_abs",
    "absCn0": "Cn0_abs",
    "cxq": "CXq",
    "cyr": "CYr",
    "cyp": "CYp",
    "czq": "CZq",
    "clr": "Clr",
    "clp": "Clp",
    "cmq": "Cmq",
    "cnr": "Cnr",
    "cnp": "Cnp",
    "dclda": "Cl_da",
    "dcldr": "Cl_dr",
    "dcnda": "Cn_da",
    "dcndr": "Cn_dr",
}


def build(dml: Path) -> dict:
    model = read_daveml(dml)
    tables = {}
    for f in model.functions:
        key = TABLES[f.dependent]
        for iv in f.independents:
            if iv.extrapolate != "neither" or iv.interpolate != "linear":
                raise SystemExit(f"{f.name}: expected linear tables held at their ends")
        tables[key] = {
            "axes": [AXIS_NAMES[iv.var_id] for iv in f.independents],
            "breakpoints": [iv.breakpoints.tolist() for iv in f.independents],
            "values": f.table.data.tolist(),
        }
    if set(tables) != set(TABLES.values()):
        raise SystemExit(f"tables missing: {set(TABLES.values()) - set(tables)}")
    cy = model.constants("cy0")  # -0.02*beta + 0.021*dail + 0.086*drdr
    cz = model.constants("cz1")  # czt*(1 - (beta/rtd)^2) - 0.19*del
    rtd = model.constants("rtd")  # 180 / 3.14159265
    constants = {
        "de_scale": model.constants("del")[0],
        "da_scale": model.constants("dail")[0],
        "dr_scale": model.constants("drdr")[0],
        "CY_beta": cy[0],
        "CY_da": cy[1],
        "CY_dr": cy[2],
        "CZ_de": cz[2],
        "rtd": rtd[0] / rtd[1],
        "cbar_ft": model.variables["cbar"].initial,
        "bspan_ft": model.variables["bspan"].initial,
        "sref_ft2": model.variables["sref"].initial,
    }
    if len(cz) != 3 or cz[:2] != [1.0, 2.0] or len(cy) != 3 or len(rtd) != 2:
        raise SystemExit(f"unexpected build-up constants: cy {cy}, cz {cz}, rtd {rtd}")
    return {
        "source": "NASA F16_aero.dml (Garza & Morelli, NASA TM-2003-212145, after Stevens & "
        f"Lewis / NASA TP-1538), {model.header.get('version', '')}",
        "generated_by": "tools/make_f16_tables.py",
        "conventions": "angles deg; rates non-dimensional p_hat = p b/2V, q_hat = q c/2V, "
        "r_hat = r b/2V; body axes x fwd, z down; moments about the MRC (35 % MAC)",
        "constants": constants,
        "tables": tables,
    }


def main(argv: list[str]) -> int:
    dml = Path(argv[1]) if len(argv) > 1 else DEFAULT_DML
    data = build(dml)
    from tunnelsid.rig import f16

    model = read_daveml(dml)
    tables = f16.F16Tables.from_dict(data)
    worst = 0.0
    for shot in model.shots:
        got = f16.coefficients_from_dml_inputs(
            {model.resolve(s.key): s.value for s in shot.inputs}, tables
        )
        for s in shot.outputs:
            name = f16.DML_OUTPUTS.get(model.resolve(s.key))
            if name:
                worst = max(worst, abs(float(got[name]) - s.value))
    if worst > 1e-6:
        raise SystemExit(f"the generated tables miss the check cases by {worst:g}")
    text = json.dumps(data, indent=1)
    OUT.parent.mkdir(parents=True, exist_ok=True)
    OUT.write_text(text + "\n", encoding="utf-8")
    print(f"wrote {OUT} ({len(text)} bytes); 16 check cases reproduced to {worst:.1e}")
    return 0


if __name__ == "__main__":
    np.set_printoptions(precision=6)
    raise SystemExit(main(sys.argv))
