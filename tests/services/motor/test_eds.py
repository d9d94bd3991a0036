"""epos4.eds against the manual: every object's index, subindex, data type, access
and PDO mapping, read from the file's text.

The expected numbers are written here, from the EPOS4 Firmware Specification
(maxon, rel8234) and CiA 301 / CiA 402 (data type codes: CiA 301's table 44), not
taken from ``services/motor/objects.py``: a wrong number in our own tables must not
check itself. The types objects.py's docstring marks ASSUMPTION (0x3001, 0x30D1,
0x30D2, 0x6007) are the same assumptions here.
"""

from __future__ import annotations

import configparser
from importlib import resources

import canopen
import pytest
from canopen.objectdictionary import ODArray, ODRecord, ODVariable

from services.motor.od import build_object_dictionary

# CiA 301 data type codes
BOOLEAN, INTEGER8, INTEGER16, INTEGER32 = 0x0001, 0x0002, 0x0003, 0x0004
UNSIGNED8, UNSIGNED16, UNSIGNED32, VISIBLE_STRING = 0x0005, 0x0006, 0x0007, 0x0009
# CiA 306 object types
VAR, ARRAY, RECORD = 0x7, 0x8, 0x9


def _manual() -> dict[tuple[int, int], tuple[int, str, bool]]:
    """(index, subindex) -> (data type, access, PDO-mappable) of the objects we use."""
    m: dict[tuple[int, int], tuple[int, str, bool]] = {
        (0x1000, 0): (UNSIGNED32, "ro", False),  # device type
        (0x1001, 0): (UNSIGNED8, "ro", True),  # error register
        (0x1005, 0): (UNSIGNED32, "rw", False),  # COB-ID SYNC
        (0x1006, 0): (UNSIGNED32, "rw", False),  # communication cycle period [us]
        (0x1008, 0): (VISIBLE_STRING, "const", False),  # manufacturer device name
        (0x1014, 0): (UNSIGNED32, "rw", False),  # COB-ID EMCY
        (0x1016, 0): (UNSIGNED8, "const", False),  # consumer heartbeat time: count
        (0x1016, 1): (UNSIGNED32, "rw", False),  # producer id << 16 | time [ms]
        (0x1017, 0): (UNSIGNED16, "rw", False),  # producer heartbeat time [ms]
        (0x1018, 0): (UNSIGNED8, "const", False),  # identity: count
        (0x1018, 1): (UNSIGNED32, "ro", False),  # vendor-ID
        (0x1018, 2): (UNSIGNED32, "ro", False),  # product code
        (0x1018, 3): (UNSIGNED32, "ro", False),  # revision number
        (0x1018, 4): (UNSIGNED32, "ro", False),  # serial number
        (0x3001, 0): (UNSIGNED8, "const", False),  # motor data: count
        (0x3001, 1): (UNSIGNED32, "rw", False),  # nominal current [mA]
        (0x3001, 2): (UNSIGNED32, "rw", False),  # output current limit [mA]
        (0x3001, 3): (UNSIGNED8, "rw", False),  # number of pole pairs
        (0x3001, 4): (UNSIGNED16, "rw", False),  # thermal time constant winding [0.1 s]
        (0x3001, 5): (UNSIGNED32, "rw", False),  # torque constant [uNm/A]
        (0x30D1, 0): (UNSIGNED8, "const", False),  # current actual values: count
        (0x30D1, 1): (INTEGER32, "ro", True),  # current actual value averaged [mA]
        (0x30D1, 2): (INTEGER32, "ro", True),  # current actual value [mA]
        (0x30D2, 0): (UNSIGNED8, "const", False),  # torque actual values: count
        (0x30D2, 1): (INTEGER16, "ro", True),  # torque actual value averaged [per mille]
        (0x6007, 0): (INTEGER16, "rw", False),  # abort connection option code
        (0x603F, 0): (UNSIGNED16, "ro", True),  # error code
        (0x6040, 0): (UNSIGNED16, "rw", True),  # controlword
        (0x6041, 0): (UNSIGNED16, "ro", True),  # statusword
        (0x605A, 0): (INTEGER16, "rw", False),  # quick stop option code
        (0x6060, 0): (INTEGER8, "rw", True),  # modes of operation
        (0x6061, 0): (INTEGER8, "ro", True),  # modes of operation display
        (0x6064, 0): (INTEGER32, "ro", True),  # position actual value [inc]
        (0x606C, 0): (INTEGER32, "ro", True),  # velocity actual value
        (0x6071, 0): (INTEGER16, "rw", True),  # target torque [per mille of 0x6076]
        (0x6072, 0): (UNSIGNED16, "rw", True),  # max torque [per mille of 0x6076]
        (0x6076, 0): (UNSIGNED32, "rw", False),  # motor rated torque
        (0x6077, 0): (INTEGER16, "ro", True),  # torque actual value [per mille]
        (0x60C2, 0): (UNSIGNED8, "const", False),  # interpolation time period: count
        (0x60C2, 1): (UNSIGNED8, "rw", False),  # interpolation time period value
        (0x60C2, 2): (INTEGER8, "rw", False),  # interpolation time index (10^index s)
        (0x6502, 0): (UNSIGNED32, "ro", False),  # supported drive modes
    }
    for n in range(4):  # CiA 301: RPDO 0x1400 / 0x1600, TPDO 0x1800 / 0x1A00, + n
        for comm, mapping, tx in ((0x1400 + n, 0x1600 + n, False), (0x1800 + n, 0x1A00 + n, True)):
            m[(comm, 0)] = (UNSIGNED8, "const", False)  # highest sub-index supported
            m[(comm, 1)] = (UNSIGNED32, "rw", False)  # COB-ID
            m[(comm, 2)] = (UNSIGNED8, "rw", False)  # transmission type
            if tx:
                m[(comm, 3)] = (UNSIGNED16, "rw", False)  # inhibit time [100 us]
                m[(comm, 5)] = (UNSIGNED16, "rw", False)  # event timer [ms]
            m[(mapping, 0)] = (UNSIGNED8, "rw", False)  # number of mapped objects
            for sub in range(1, 9):
                m[(mapping, sub)] = (UNSIGNED32, "rw", False)  # index << 16 | sub << 8 | bits
    return m


MANUAL = _manual()
# the objects of more than one entry: ARRAY (CiA 301 0x1016) or RECORD
OBJECT_TYPES = {0x1016: ARRAY} | {index: RECORD for index in (
    0x1018, *range(0x1400, 0x1404), *range(0x1600, 0x1604), *range(0x1800, 0x1804),
    *range(0x1A00, 0x1A04), 0x3001, 0x30D1, 0x30D2, 0x60C2)}


def _eds_entries() -> tuple[dict[tuple[int, int], tuple[int, str, bool]], dict[int, int]]:
    """The file's own words: (index, subindex) -> (DataType, AccessType, PDOMapping),
    and index -> ObjectType."""
    text = resources.files("services.motor").joinpath("epos4.eds").read_text(encoding="utf-8")
    eds = configparser.RawConfigParser(inline_comment_prefixes=(";",))
    eds.optionxform = str  # type: ignore[assignment,method-assign]  # keys keep their case (CiA 306)
    eds.read_string(text)
    entries: dict[tuple[int, int], tuple[int, str, bool]] = {}
    object_types: dict[int, int] = {}
    for section in eds.sections():
        name = section.upper()
        if len(name) == 4:
            index, subindex = int(name, 16), 0
            object_types[index] = int(eds.get(section, "ObjectType"), 0)
            if object_types[index] != VAR:
                continue
        elif "SUB" in name:
            head, sub = name.split("SUB")
            index, subindex = int(head, 16), int(sub, 16)
        else:
            continue  # FileInfo, DeviceInfo, the object lists
        entries[(index, subindex)] = (int(eds.get(section, "DataType"), 0),
                                      eds.get(section, "AccessType"),
                                      eds.get(section, "PDOMapping", fallback="0") == "1")
    return entries, object_types


def test_every_object_of_the_eds_is_the_manuals() -> None:
    entries, object_types = _eds_entries()
    assert set(entries) == set(MANUAL), (
        f"in the EDS only: {sorted(set(entries) - set(MANUAL))}; "
        f"missing from it: {sorted(set(MANUAL) - set(entries))}")
    wrong = {f"0x{i:04X}:{s:02X}": (entries[(i, s)], MANUAL[(i, s)])
             for i, s in sorted(MANUAL) if entries[(i, s)] != MANUAL[(i, s)]}
    assert wrong == {}, "(EDS, manual) of each object that differs"
    assert {i: t for i, t in object_types.items() if t != VAR} == OBJECT_TYPES


def test_the_loader_gives_canopen_the_same_objects() -> None:
    od = build_object_dictionary(1)
    for (index, subindex), (data_type, access, pdo) in MANUAL.items():
        item = od[index]
        var = item if isinstance(item, ODVariable) else item[subindex]
        assert (var.index, var.subindex, var.data_type, var.access_type, var.pdo_mappable) == (
            index, subindex, data_type, access, pdo)
    assert isinstance(od[0x1016], ODArray) and isinstance(od[0x3001], ODRecord)


@pytest.mark.parametrize("node_id", [1, 127])
def test_the_file_loads_with_canopens_own_import(node_id: int) -> None:
    """canopen.import_od on the file itself (a path, as a user would)."""
    with resources.as_file(resources.files("services.motor").joinpath("epos4.eds")) as path:
        od = canopen.import_od(str(path), node_id)
    tpdo1, name = od[0x1800], od[0x1008]
    assert isinstance(tpdo1, ODRecord) and isinstance(name, ODVariable)
    assert tpdo1[1].default == 0x180 + node_id
    assert name.default == "EPOS4"
