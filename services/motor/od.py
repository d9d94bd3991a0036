"""Build the ``canopen.ObjectDictionary`` of an EPOS4 from ``objects.OBJECTS``.

The same dictionary serves the master (a ``canopen.RemoteNode``, so it knows the
types of what it reads and maps) and the simulated drive (a ``canopen.LocalNode``).
"""

from __future__ import annotations

import canopen
from canopen import objectdictionary as cod

from services.motor import objects as obj

_TYPES: dict[str, int] = {
    obj.BOOL: cod.BOOLEAN,
    obj.I8: cod.INTEGER8,
    obj.I16: cod.INTEGER16,
    obj.I32: cod.INTEGER32,
    obj.U8: cod.UNSIGNED8,
    obj.U16: cod.UNSIGNED16,
    obj.U32: cod.UNSIGNED32,
    obj.STR: cod.VISIBLE_STRING,
}


def _variable(entry: obj.Entry, node_id: int) -> cod.ODVariable:
    var = cod.ODVariable(entry.name, entry.index, entry.subindex)
    var.data_type = _TYPES[entry.data_type]
    var.access_type = entry.access
    var.pdo_mappable = entry.pdo
    default = entry.default
    if isinstance(default, int) and entry.node_relative:
        default = default + node_id
    var.default = default  # type: ignore[assignment]  # strings for VISIBLE_STRING
    return var


def build_object_dictionary(node_id: int) -> canopen.ObjectDictionary:
    """The object dictionary of an EPOS4 with node id ``node_id`` (1..127).

    Raises ValueError for a node id outside 1..127.
    """
    if not 1 <= node_id <= 127:
        raise ValueError(f"node id {node_id} outside 1..127")
    od = canopen.ObjectDictionary()
    od.node_id = node_id
    records: dict[int, cod.ODRecord] = {}
    for entry in obj.OBJECTS:
        var = _variable(entry, node_id)
        if entry.record is None:
            od.add_object(var)
            continue
        record = records.get(entry.index)
        if record is None:
            record = cod.ODRecord(entry.record, entry.index)
            records[entry.index] = record
            od.add_object(record)
        record.add_member(var)
    return od
