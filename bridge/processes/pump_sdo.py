"""The SDO server of a pump node, shared by the emulator's pumps and the serial gateway."""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Callable
from typing import Any

import canopen

from bridge.node import Endpoint
from patient_emulator.pump import PumpConfig, PumpError, PumpStateError
from protocols.descriptions import OD_CONSUMER_HEARTBEAT, OD_ERROR_REGISTER, pump_object_dictionary

__all__ = ["add_pump_sdo_server"]

logger = logging.getLogger(__name__)

# SDO abort codes (CiA 301)
_ABORT_VALUE_RANGE = 0x06090030
_ABORT_DEVICE_STATE = 0x08000022


_PUMP_OD_FIELDS: dict[tuple[int, int], str] = {
    f.metadata["od"]: f.name
    for f in dataclasses.fields(PumpConfig)
    if f.metadata["od"] != OD_CONSUMER_HEARTBEAT
}


def _config_value(config: PumpConfig, index: int, subindex: int) -> int | None:
    """The OD value of ``config`` at (index, subindex), None if it is not a config object."""
    if (index, subindex) == OD_CONSUMER_HEARTBEAT:
        return config.consumer_heartbeat_entry
    name = _PUMP_OD_FIELDS.get((index, subindex))
    return None if name is None else int(getattr(config, name))


def _configured(config: PumpConfig, index: int, subindex: int, value: int) -> PumpConfig | None:
    """``config`` with the OD write applied (None: not a config object). Raises PumpError."""
    if (index, subindex) == OD_CONSUMER_HEARTBEAT:
        return dataclasses.replace(
            config, heartbeat_producer_id=(value >> 16) & 0xFF, consumer_heartbeat_ms=value & 0xFFFF
        )
    name = _PUMP_OD_FIELDS.get((index, subindex))
    changes: dict[str, Any] = {} if name is None else {name: value}
    return dataclasses.replace(config, **changes) if changes else None


def add_pump_sdo_server(
    endpoint: Endpoint,
    node: int,
    *,
    config: Callable[[], PumpConfig],
    reconfigure: Callable[[PumpConfig], None],
    error_register: Callable[[], int],
    serving: Callable[[], bool],
) -> canopen.LocalNode:
    """The SDO server of a pump node: the object dictionary of PROTOCOL.md 4.4 tied to a device.

    Reads of 0x2000-0x2006 and 0x1016:1 return ``config()``'s values, 0x1001 ``error_register()``,
    the other objects the EDS values. A write of a configuration object calls ``reconfigure``
    with the new configuration; a :class:`PumpStateError` from it aborts the write with
    0x08000022 (not in the present device state), a :class:`PumpError` (out of range) with
    0x06090030. Shared by the emulator's pumps and the serial gateway
    (``bridge.processes.gateway``).
    """
    local = endpoint.add_sdo_server(node, pump_object_dictionary(node), serving)

    def read(index: int, subindex: int, od: Any) -> int | None:
        if index == OD_ERROR_REGISTER.index:
            return error_register()
        return _config_value(config(), index, subindex)

    def write(index: int, subindex: int, od: Any, data: bytes) -> None:
        value = int.from_bytes(data, "little")
        try:
            new = _configured(config(), index, subindex, value)
            if new is not None:
                reconfigure(new)
        except PumpStateError as exc:
            logger.warning(
                "node 0x%02X: SDO write 0x%04X:%d refused: %s", node, index, subindex, exc
            )
            raise canopen.SdoAbortedError(_ABORT_DEVICE_STATE) from exc
        except PumpError as exc:
            logger.warning(
                "node 0x%02X: SDO write 0x%04X:%d refused: %s", node, index, subindex, exc
            )
            raise canopen.SdoAbortedError(_ABORT_VALUE_RANGE) from exc

    local.add_read_callback(read)
    local.add_write_callback(write)
    return local
