"""The register codec agrees with pymodbus's own conversions; register maps group into reads."""

from __future__ import annotations

import pytest
from pymodbus.client import ModbusTcpClient as C

from tunnelsid.rig.config import Register
from tunnelsid.rig.registers import DEFAULT_MAP, blocks, decode, encode


@pytest.mark.parametrize("order", ["big", "little"])
@pytest.mark.parametrize(
    "typ,dt,value",
    [
        ("float32", C.DATATYPE.FLOAT32, -12.375),
        ("float64", C.DATATYPE.FLOAT64, 1234.5678901234),
        ("uint32", C.DATATYPE.UINT32, 305419896),
        ("int16", C.DATATYPE.INT16, -1234),
        ("uint16", C.DATATYPE.UINT16, 54321),
    ],
)
def test_codec_matches_pymodbus(order, typ, dt, value):
    r = Register("x", "holding", 0, typ)
    words = encode(value, r, order)
    assert words == C.convert_to_registers(value, dt, word_order=order)
    assert decode(words, r, order) == pytest.approx(value, rel=1e-7)


def test_scale_and_offset_map_raw_counts_to_engineering_units():
    r = Register("qbar", "input", 0, "int16", "Pa", scale=0.1, offset=-100.0)
    assert encode(1200.0, r) == [13000]
    assert decode([13000], r) == pytest.approx(1200.0)
    with pytest.raises(ValueError, match="does not fit int16"):
        encode(5000.0, r)


def test_default_map_reads_in_one_block_and_has_no_overlaps():
    inputs = [r for r in DEFAULT_MAP if r.table == "input"]
    assert len(blocks(inputs)) == 1
    for table in ("holding", "input"):
        used = set()
        for r in (r for r in DEFAULT_MAP if r.table == table):
            span = set(range(r.address, r.address + r.width))
            assert not used & span, r
            used |= span
