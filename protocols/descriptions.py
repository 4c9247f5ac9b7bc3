"""The machine-readable descriptions shipped with the package: the DBC and the EDS files.

``tiva_can.dbc`` describes every process frame for cantools (and any CAN tool): signal names
are the codec's attribute names, scaling gives the protocol's physical values, the E2E CRC and
counter are plain signals, ``PUMP_CMD`` is multiplexed by ``command``. It names the CiA 301
frames of the bus too (NMT, the heartbeats, SDO both ways, EMCY of the devices), so that a
session's whole CAN log decodes. ``eds/syringe_pump.eds``
(both pumps; COB-IDs ``$NODEID``-relative) and ``eds/bis_monitor.eds`` describe the devices'
object dictionaries for canopen; their PDO mappings reproduce the DBC layouts bit for bit.
"""

from __future__ import annotations

import enum
import importlib.resources
from pathlib import Path
from typing import TYPE_CHECKING, Final, NamedTuple

from protocols.ids import NODE_BIS_MONITOR, NODE_PROPOFOL_PUMP, NODE_REMIFENTANIL_PUMP, _pump

if TYPE_CHECKING:
    import canopen
    import cantools.database

__all__ = [
    "BIS_MONITOR_EDS",
    "DBC",
    "PUMP_DRUGS",
    "SECURE_DBC",
    "SECURE_TRAILER",
    "SYRINGE_PUMP_EDS",
    "DrugCode",
    "OdObject",
    "bis_monitor_object_dictionary",
    "load_dbc",
    "load_secure_dbc",
    "pump_object_dictionary",
    "secure_dbc_text",
]

_ROOT: Final = Path(str(importlib.resources.files("protocols")))
#: the DBC of the process frames
DBC: Final = _ROOT / "tiva_can.dbc"
#: the EDS of a syringe pump (both pumps)
SYRINGE_PUMP_EDS: Final = _ROOT / "eds" / "syringe_pump.eds"
#: the EDS of the BIS monitor
BIS_MONITOR_EDS: Final = _ROOT / "eds" / "bis_monitor.eds"


class OdObject(NamedTuple):
    """An object of an object dictionary: index and subindex (0 for a VAR)."""

    index: int  # type: ignore[assignment]  # shadows tuple.index (the CiA 301 name)
    subindex: int = 0


# the objects of the pump OD that the code names; the EDS is their source (checked against it by
# tests/unit/test_dbc_eds.py)
OD_ERROR_REGISTER: Final = OdObject(0x1001)
OD_CONSUMER_HEARTBEAT: Final = OdObject(0x1016, 1)
OD_DRUG_CODE: Final = OdObject(0x2000)
OD_CONCENTRATION_UG_ML: Final = OdObject(0x2001)
OD_SYRINGE_VOLUME: Final = OdObject(0x2002)
OD_MAX_RATE: Final = OdObject(0x2003)
OD_CMD_TIMEOUT: Final = OdObject(0x2004)
OD_FALLBACK: Final = OdObject(0x2005)
OD_HOLD_MAX: Final = OdObject(0x2006)


class DrugCode(enum.IntEnum):
    """Object 0x2000 of a syringe pump."""

    PROPOFOL = 1
    REMIFENTANIL = 2


#: per pump node id: drug code and concentration in ug/mL (PROTOCOL.md 4.4 defaults)
PUMP_DRUGS: Final = {
    NODE_PROPOFOL_PUMP: (DrugCode.PROPOFOL, 20_000),
    NODE_REMIFENTANIL_PUMP: (DrugCode.REMIFENTANIL, 50),
}


def load_dbc() -> cantools.database.can.Database:
    """The process frames as a cantools database (strict loading: no overlapping signals)."""
    import cantools.database

    return cantools.database.load_file(str(DBC), database_format="dbc", strict=True)  # type: ignore[return-value]


#: the secure profile's frames (PROTOCOL.md section 9), made from ``tiva_can.dbc`` by
#: :func:`secure_dbc_text` (``python -m protocols.descriptions`` writes it)
SECURE_DBC: Final = _ROOT / "tiva_can_secure.dbc"
#: the trailer of a secured frame: name, start bit, length in bits (little-endian, unsigned)
SECURE_TRAILER: Final = (("secoc_n", 64, 8), ("secoc_fv24", 72, 24), ("secoc_mac", 96, 64))


def secure_dbc_text() -> str:
    """``tiva_can.dbc`` as the secure profile carries it: every message a CAN FD frame of 20
    bytes on the same identifier, its signals where they were, then the trailer
    (:data:`SECURE_TRAILER`: the classic length, the freshness value's low 24 bits, the MAC)."""
    import collections
    import copy

    from cantools.database.can import Database, Message, Signal
    from cantools.database.can.formats.dbc.dbc_attribute import DbcAttribute
    from cantools.database.can.formats.dbc.dbc_attribute_definition import (
        DbcAttributeDefinition,
    )
    from cantools.database.can.formats.dbc.dbc_specifics import DbcSpecifics

    from protocols.secoc import SECURED_LENGTH

    classic = load_dbc()
    messages = []
    for m in classic.messages:
        trailer = [
            Signal(
                name,
                start,
                length,
                is_signed=False,
                minimum=0,
                maximum=(1 << length) - 1,
                receivers=list(m.signals[0].receivers),
            )
            for name, start, length in SECURE_TRAILER
        ]
        messages.append(
            Message(
                frame_id=m.frame_id,
                name=m.name,
                length=SECURED_LENGTH,
                signals=[copy.deepcopy(sig) for sig in m.signals] + trailer,
                senders=list(m.senders),
                comment=m.comment,
                is_fd=True,
                strict=True,
            )
        )
    # BusType "CAN FD" makes cantools write (and read back) every message's VFrameFormat
    bus_type = DbcAttributeDefinition("BusType", default_value="CAN", type_name="STRING")
    specifics = DbcSpecifics(
        attributes=collections.OrderedDict(BusType=DbcAttribute("CAN FD", bus_type)),
        attribute_definitions=collections.OrderedDict(BusType=bus_type),
    )
    db = Database(
        messages=messages,
        nodes=classic.nodes,
        version=f"{classic.version} secure profile S1",
        dbc_specifics=specifics,
    )
    return db.as_dbc_string().replace("\r\n", "\n")


def load_secure_dbc() -> cantools.database.can.Database:
    """The secured frames as a cantools database (strict)."""
    import cantools.database

    return cantools.database.load_file(str(SECURE_DBC), database_format="dbc", strict=True)  # type: ignore[return-value]


def pump_object_dictionary(node_id: int) -> canopen.ObjectDictionary:
    """The object dictionary of pump ``node_id`` (0x21 or 0x22) with its defaults.

    The EDS is loaded with ``node_id`` (its COB-IDs are ``$NODEID``-relative), then the drug code
    (0x2000) and the concentration (0x2001) defaults are set to those of that pump: an EDS holds
    one default per object, and the two pumps differ only there. Usable by
    ``canopen.LocalNode`` (the device) and ``canopen.RemoteNode`` (the controller's view).
    """
    _pump(node_id)
    import canopen

    od = canopen.import_od(str(SYRINGE_PUMP_EDS), node_id)
    drug, concentration_ug_ml = PUMP_DRUGS[node_id]
    for obj, value in ((OD_DRUG_CODE, int(drug)), (OD_CONCENTRATION_UG_ML, concentration_ug_ml)):
        entry = od[obj.index]
        if not isinstance(entry, canopen.objectdictionary.ODVariable):
            raise TypeError(f"{SYRINGE_PUMP_EDS}: 0x{obj.index:04X} must be a VAR, is {entry!r}")
        entry.default = value
    return od


def bis_monitor_object_dictionary(node_id: int = NODE_BIS_MONITOR) -> canopen.ObjectDictionary:
    """The object dictionary of the BIS monitor (node 0x30 unless told otherwise)."""
    import canopen

    return canopen.import_od(str(BIS_MONITOR_EDS), node_id)


if __name__ == "__main__":  # regenerate the secure profile's DBC from the classic one
    SECURE_DBC.write_text(secure_dbc_text(), encoding="utf-8")
    print(f"wrote {SECURE_DBC}")
