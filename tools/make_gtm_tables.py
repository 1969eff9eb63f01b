"""Generate tunnelsid/resources/gtm_t2.json from NASA's GTM T-2 aero database (run once).

    python tools/make_gtm_tables.py [../shared/data/GTM_T2_aerodatabase.mat]

Keeps the tables tunnelsid.rig.gtm uses: ``C6_bas`` (static CX CY CZ Cl Cm Cn on alpha x
beta), ``dC3_ele`` at stabilizer 0 (CX CZ Cm on alpha x beta x elevator), ``dC6_ail`` (right
aileron), ``dC6_rud`` (negative rudder), and the rate tables ``dC3_p``, ``dC3_q``, ``dC3_r``.
Each array is stored as float32, little-endian, C order, zlib-compressed and base64-encoded
(about 330 kB in all, against 1.3 MB as decimal text); values therefore equal the .mat's to
float32 rounding (relative 2**-24).
"""

from __future__ import annotations

import base64
import json
import sys
import zlib
from pathlib import Path

import numpy as np
import scipy.io

REPO = Path(__file__).resolve().parents[1]
DEFAULT_MAT = REPO.parent / "shared" / "data" / "GTM_T2_aerodatabase.mat"
OUT = REPO / "tunnelsid" / "resources" / "gtm_t2.json"

SIX = ["CX", "CY", "CZ", "Cl", "Cm", "Cn"]


def encode(a: np.ndarray) -> str:
    raw = np.ascontiguousarray(np.asarray(a, dtype="<f4")).tobytes()
    return base64.b64encode(zlib.compress(raw, 9)).decode("ascii")


def table(axes, breakpoints, data, components) -> dict:
    data = np.asarray(data, dtype=float)
    shape = [len(b) for b in breakpoints] + [len(components)]
    if list(data.shape) != shape:
        raise SystemExit(f"unexpected shape {data.shape}, expected {shape}")
    return {
        "axes": axes,
        "breakpoints": [np.asarray(b, dtype=float).tolist() for b in breakpoints],
        "components": components,
        "shape": shape,
        "data": encode(data),
    }


def build(mat: Path) -> dict:
    m = scipy.io.loadmat(mat, squeeze_me=True, struct_as_record=False)
    bas, ele, ail, rud = m["C6_bas"], m["dC3_ele"], m["dC6_ail"], m["dC6_rud"]
    stab0 = int(np.flatnonzero(np.asarray(ele.stab) == 0)[0])
    ab = [bas.alpha, bas.beta]
    tables = {
        "C6_bas": table(["alpha", "beta"], ab, bas.data, SIX),
        "dC3_ele": table(
            ["alpha", "beta", "de"],
            [ele.alpha, ele.beta, ele.elev],
            ele.data[:, :, stab0],
            ["CX", "CZ", "Cm"],
        ),
        "dC6_ail": table(["alpha", "beta", "da"], [ail.alpha, ail.beta, ail.ail], ail.data, SIX),
        "dC6_rud": table(["alpha", "beta", "dr"], [rud.alpha, rud.beta, rud.rud], rud.data, SIX),
        "dC3_p": table(
            ["alpha", "p_hat"],
            [m["dC3_p"].alpha, m["dC3_p"].phat],
            m["dC3_p"].data,
            ["CY", "Cl", "Cn"],
        ),
        "dC3_q": table(
            ["alpha", "q_hat"],
            [m["dC3_q"].alpha, m["dC3_q"].qhat],
            m["dC3_q"].data,
            ["CX", "CZ", "Cm"],
        ),
        "dC3_r": table(
            ["alpha", "r_hat"],
            [m["dC3_r"].alpha, m["dC3_r"].rhat],
            m["dC3_r"].data,
            ["CY", "Cl", "Cn"],
        ),
    }
    return {
        "source": f"NASA GTM T-2 aero database ({m.get('ver', '')}), {mat.name}",
        "generated_by": "tools/make_gtm_tables.py",
        "encoding": "each table's data: float32 little-endian, C order (axes..., components), "
        "zlib-compressed, base64",
        "notes": {
            "dC3_ele": f"stabilizer at 0 deg (index {stab0} of {list(map(int, ele.stab))})",
            "dC6_ail": str(ail.note),
            "dC6_rud": str(rud.note),
            "rates": "the .mat's doc strings: "
            + "; ".join(str(m[k].doc) for k in ("dC3_p", "dC3_q", "dC3_r")),
        },
        "tables": tables,
    }


def main(argv: list[str]) -> int:
    mat = Path(argv[1]) if len(argv) > 1 else DEFAULT_MAT
    data = build(mat)
    text = json.dumps(data, indent=1)
    OUT.parent.mkdir(parents=True, exist_ok=True)
    OUT.write_text(text + "\n", encoding="utf-8")
    print(f"wrote {OUT} ({len(text)} bytes)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv))
