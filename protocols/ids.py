"""Node ids and COB-IDs of TIVA-CAN v1 (PROTOCOL.md sections 1 and 2).

The process frames sit on the CiA 301 predefined connection set: ``PUMP_STATUS`` is TPDO1
(0x180 + node id), ``PUMP_VOLUME`` TPDO2 (0x280 + id), ``PUMP_CMD`` RPDO1 (0x200 + id), and the
BIS monitor's ``BIS_PROC1..3`` its TPDO1..3.
"""

from __future__ import annotations

from typing import Final

#: CANopen node ids (PROTOCOL.md section 1)
NODE_CONTROLLER: Final = 0x01
NODE_PROPOFOL_PUMP: Final = 0x21
NODE_REMIFENTANIL_PUMP: Final = 0x22
NODE_BIS_MONITOR: Final = 0x30
#: the two syringe pumps, drug 1 then drug 2
PUMP_NODE_IDS: Final = (NODE_PROPOFOL_PUMP, NODE_REMIFENTANIL_PUMP)
#: every device the controller consumes the heartbeat of: both pumps, then the monitor
DEVICE_NODE_IDS: Final = (*PUMP_NODE_IDS, NODE_BIS_MONITOR)
#: valid CANopen node ids (CiA 301)
NODE_ID_MIN: Final = 1
NODE_ID_MAX: Final = 127

#: fixed COB-IDs
COB_NMT: Final = 0x000
COB_SIM_CLOCK: Final = 0x010
COB_SIM_ACK: Final = 0x011
#: function-code bases of the predefined connection set (add the node id)
EMCY_BASE: Final = 0x080
TPDO1_BASE: Final = 0x180
RPDO1_BASE: Final = 0x200
TPDO2_BASE: Final = 0x280
TPDO3_BASE: Final = 0x380
SDO_TX_BASE: Final = 0x580
SDO_RX_BASE: Final = 0x600
HEARTBEAT_BASE: Final = 0x700

COB_BIS_PROC1: Final = TPDO1_BASE + NODE_BIS_MONITOR  # 0x1B0
COB_BIS_PROC2: Final = TPDO2_BASE + NODE_BIS_MONITOR  # 0x2B0
COB_BIS_PROC3: Final = TPDO3_BASE + NODE_BIS_MONITOR  # 0x3B0


def _node(node_id: int) -> int:
    if not NODE_ID_MIN <= node_id <= NODE_ID_MAX:
        raise ValueError(
            f"node_id: {node_id!r} is out of range, must be {NODE_ID_MIN}..{NODE_ID_MAX}"
        )
    return node_id


def _pump(node_id: int) -> int:
    if node_id not in PUMP_NODE_IDS:
        raise ValueError(
            f"node_id: 0x{node_id:02X} is not a pump, must be one of "
            + ", ".join(f"0x{n:02X}" for n in PUMP_NODE_IDS)
        )
    return node_id


def emcy_cob_id(node_id: int) -> int:
    """COB-ID of the EMCY frames of ``node_id`` (0x080 + id)."""
    return EMCY_BASE + _node(node_id)


def heartbeat_cob_id(node_id: int) -> int:
    """COB-ID of the heartbeat of ``node_id`` (0x700 + id)."""
    return HEARTBEAT_BASE + _node(node_id)


def sdo_tx_cob_id(node_id: int) -> int:
    """COB-ID of the SDO responses of server ``node_id`` (0x580 + id)."""
    return SDO_TX_BASE + _node(node_id)


def sdo_rx_cob_id(node_id: int) -> int:
    """COB-ID of the SDO requests to server ``node_id`` (0x600 + id)."""
    return SDO_RX_BASE + _node(node_id)


def pump_cmd_cob_id(node_id: int) -> int:
    """COB-ID of ``PUMP_CMD`` (RPDO1) of pump ``node_id``: 0x221 or 0x222."""
    return RPDO1_BASE + _pump(node_id)


def pump_status_cob_id(node_id: int) -> int:
    """COB-ID of ``PUMP_STATUS`` (TPDO1) of pump ``node_id``: 0x1A1 or 0x1A2."""
    return TPDO1_BASE + _pump(node_id)


def pump_volume_cob_id(node_id: int) -> int:
    """COB-ID of ``PUMP_VOLUME`` (TPDO2) of pump ``node_id``: 0x2A1 or 0x2A2."""
    return TPDO2_BASE + _pump(node_id)


def is_sdo(cob_id: int) -> bool:
    """True for an SDO request or response COB-ID (handled by the canopen package)."""
    return (
        SDO_TX_BASE + NODE_ID_MIN <= cob_id <= SDO_TX_BASE + NODE_ID_MAX
        or SDO_RX_BASE + NODE_ID_MIN <= cob_id <= SDO_RX_BASE + NODE_ID_MAX
    )


#: COB-IDs whose frames carry the E2E Profile 11 header (bytes 0-1): the process frames.
#: EMCY, NMT, SDO and heartbeat stay plain CiA 301 (see protocols/README.md, spec fix 1).
E2E_COB_IDS: Final = frozenset(
    {COB_SIM_CLOCK, COB_SIM_ACK, COB_BIS_PROC1, COB_BIS_PROC2, COB_BIS_PROC3}
    | {base + n for n in PUMP_NODE_IDS for base in (TPDO1_BASE, TPDO2_BASE, RPDO1_BASE)}
)
