"""The MAVLink parameter protocol of one endpoint, as PX4 serves it [mavlink_parameters.cpp]:
PARAM_REQUEST_LIST (every parameter, one PARAM_VALUE each), PARAM_REQUEST_READ (by name or
index) and PARAM_SET (answered with the value now in force, refused or not).

Parameters are indexed in the order of ``Parameters.names()``. INT32 parameters travel
bytewise in PARAM_VALUE's float field (PX4's encoding). Unknown names, bad indices and values
a parameter refuses get a STATUSTEXT reason and are counted as ``bad_param``.
"""

from __future__ import annotations

import struct
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from pymavlink.dialects.v20 import common as mavlink

from autopilot_emulator.messages import DENIED, Result
from autopilot_emulator.params import INT32, ParameterError, Parameters

if TYPE_CHECKING:
    from autopilot_emulator.link import Link

_INT_TYPES = (mavlink.MAV_PARAM_TYPE_INT32, mavlink.MAV_PARAM_TYPE_UINT32,
              mavlink.MAV_PARAM_TYPE_INT16, mavlink.MAV_PARAM_TYPE_UINT16,
              mavlink.MAV_PARAM_TYPE_INT8, mavlink.MAV_PARAM_TYPE_UINT8)


class ParamProtocol:
    """PARAM_* messages of one endpoint; ``send(link, msg)`` answers on the link asked,
    ``reject(result, reason, cause)`` reports a refusal, ``for_us(sysid, compid)`` checks
    (and counts) the addressing."""

    def __init__(self, params: Parameters, send: Callable[[Link, Any], None],
                 reject: Callable[[int, str, str], Result],
                 for_us: Callable[..., bool]) -> None:
        self.params = params
        self.names = params.names()
        """Every parameter, in index order."""
        self.index = {n: i for i, n in enumerate(self.names)}
        """Index of each parameter by name."""
        self._send = send
        self._reject = reject
        self._for_us = for_us

    def value(self, name: str) -> tuple[float, int]:
        """PARAM_VALUE's (param_value, param_type) of a parameter."""
        value = self.params[name]
        if self.params.spec(name).kind == INT32:
            return _int_bits_to_float(int(value)), mavlink.MAV_PARAM_TYPE_INT32
        return value, mavlink.MAV_PARAM_TYPE_REAL32

    def send_value(self, link: Link, name: str) -> None:
        """One PARAM_VALUE on ``link``."""
        value, ptype = self.value(name)
        self._send(link, link.codec.param_value_encode(
            name.encode(), value, ptype, len(self.names), self.index[name]))

    def on_request_list(self, link: Link, msg: Any) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            return
        for name in self.names:
            self.send_value(link, name)

    def on_request_read(self, link: Link, msg: Any) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            return
        name = _param_id(msg.param_id)
        if msg.param_index >= 0:
            if msg.param_index >= len(self.names):
                self._reject(DENIED, f"PARAM_REQUEST_READ: no index {msg.param_index}",
                             "bad_param")
                return
            name = self.names[msg.param_index]
        if name not in self.index:
            self._reject(DENIED, f"PARAM_REQUEST_READ: unknown {name!r}", "bad_param")
            return
        self.send_value(link, name)

    def on_set(self, link: Link, msg: Any) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            return
        name = _param_id(msg.param_id)
        if name not in self.index:
            self._reject(DENIED, f"PARAM_SET: unknown {name!r}", "bad_param")
            return
        value = float(msg.param_value)
        if self.params.spec(name).kind == INT32 and msg.param_type in _INT_TYPES:
            value = float(_float_bits_to_int(value))
        try:
            self.params.set(name, value)
        except ParameterError as exc:
            self._reject(DENIED, f"PARAM_SET {exc}", "bad_param")
        self.send_value(link, name)  # PX4 answers with the value now in force


def _param_id(raw: Any) -> str:
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", "replace")
    return str(raw).rstrip("\x00")


def _int_bits_to_float(value: int) -> float:
    """PX4's bytewise encoding: an INT32's bits in PARAM_VALUE's float field."""
    return float(struct.unpack("<f", struct.pack("<i", value))[0])


def _float_bits_to_int(value: float) -> int:
    return int(struct.unpack("<i", struct.pack("<f", value))[0])
