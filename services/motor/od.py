"""The ``canopen.ObjectDictionary`` of an EPOS4, loaded from ``epos4.eds``.

The same file serves the master (a ``canopen.RemoteNode``, so it knows the types
of what it reads and maps) and the simulated drive (a ``canopen.LocalNode``, whose
power-up values are the file's ``DefaultValue`` entries). Each call parses the file
anew: the simulator changes the defaults of its own dictionary.
"""

from __future__ import annotations

import functools
import io
from importlib import resources

import canopen

#: the EDS file, package data of ``services.motor`` (pyproject.toml ships it in the wheel)
EDS_NAME = "epos4.eds"


@functools.cache
def eds_text() -> str:
    """The text of ``epos4.eds`` (read once per process)."""
    return resources.files(__package__).joinpath(EDS_NAME).read_text(encoding="utf-8")


def build_object_dictionary(node_id: int) -> canopen.ObjectDictionary:
    """The object dictionary of an EPOS4 with node id ``node_id`` (1..127), its
    ``$NODEID`` COB-IDs resolved.

    Raises ValueError for a node id outside 1..127.
    """
    if not 1 <= node_id <= 127:
        raise ValueError(f"node id {node_id} outside 1..127")
    source = io.StringIO(eds_text())
    source.name = EDS_NAME  # import_od picks the parser by the name's suffix
    od = canopen.import_od(source, node_id)
    od.node_id = node_id  # import_eds sets it only from a [DeviceComissioning] section
    return od
