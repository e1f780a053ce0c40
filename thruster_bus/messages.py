"""The DroneCAN data types the thruster bus speaks, as typed records over dronecan's DSDL.

* ``uavcan.equipment.esc.RawCommand`` (1030): int14 ``cmd[<=20]``, -8191..8191 = full reverse..
  full forward (reversible thrusters), one entry per ``esc_index``.
* ``uavcan.equipment.esc.Status`` (1034): per ESC telemetry (temperature in kelvin, as the DSDL).
* ``uavcan.protocol.NodeStatus`` (341): uptime, health, mode.
* ``uavcan.protocol.param.GetSet`` (service 11): read or write one named parameter.

The first three go through `CompiledCodec` (hot path); GetSet's unions go through dronecan's own
serialiser, as every type does in the decoder CLI.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from enum import IntEnum

import dronecan
from dronecan.dsdl import CompoundType
from dronecan.transport import (
    CompoundValue,
    bits_from_bytes,
    bytes_from_bits,
    get_active_union_field,
    get_fields,
)

from thruster_bus.codec import CompiledCodec, PayloadError

COMMAND_SCALE = 8191  # RawCommand full scale: cmd = round(u * 8191) for u in [-1, 1]
KELVIN_OFFSET = 273.15


@dataclass(frozen=True)
class DataTypeSpec:
    """A DSDL data type as the transport needs it: id, kind and the CRC seed of its signature."""

    full_name: str
    dtid: int
    is_service: bool
    base_crc: int  # seed of the multi-frame transfer CRC (CRC-16-CCITT over the type signature)
    dtype: CompoundType

    @classmethod
    def of(cls, full_name: str) -> DataTypeSpec:
        """The one spec of a dronecan type (cached: specs compare by identity too)."""
        spec = _SPECS.get(full_name)
        if spec is None:
            t = dronecan.TYPENAMES[full_name]
            spec = _SPECS[full_name] = cls(
                full_name, t.default_dtid, t.kind == CompoundType.KIND_SERVICE, t.base_crc, t
            )
        return spec


_SPECS: dict[str, DataTypeSpec] = {}


RAW_COMMAND = DataTypeSpec.of("uavcan.equipment.esc.RawCommand")
ESC_STATUS = DataTypeSpec.of("uavcan.equipment.esc.Status")
NODE_STATUS = DataTypeSpec.of("uavcan.protocol.NodeStatus")
PARAM_GETSET = DataTypeSpec.of("uavcan.protocol.param.GetSet")

_RAW_COMMAND_CODEC = CompiledCodec(RAW_COMMAND.dtype)
_ESC_STATUS_CODEC = CompiledCodec(ESC_STATUS.dtype)
_NODE_STATUS_CODEC = CompiledCodec(NODE_STATUS.dtype)
_NODE_STATUS_CONSTANTS = {c.name: c.value for c in NODE_STATUS.dtype.constants}


def encode_raw_command(cmd: Sequence[int]) -> bytes:
    return _RAW_COMMAND_CODEC.encode((cmd,))


def decode_raw_command(payload: bytes | bytearray) -> list[int]:
    return _RAW_COMMAND_CODEC.decode(payload)[0]


@dataclass(frozen=True, slots=True)
class EscStatus:
    esc_index: int
    rpm: int  # signed: negative spins in reverse
    current_A: float
    voltage_V: float
    temperature_K: float
    power_rating_pct: int  # 0..100 % of the ESC's rated power
    error_count: int = 0

    def encode(self) -> bytes:
        return _ESC_STATUS_CODEC.encode(
            (
                self.error_count,
                self.voltage_V,
                self.current_A,
                self.temperature_K,
                self.rpm,
                self.power_rating_pct,
                self.esc_index,
            )
        )

    @classmethod
    def decode(cls, payload: bytes | bytearray) -> EscStatus:
        error_count, voltage, current, temperature, rpm, power, index = _ESC_STATUS_CODEC.decode(payload)
        return cls(index, rpm, current, voltage, temperature, power, error_count)


class NodeHealth(IntEnum):
    OK = _NODE_STATUS_CONSTANTS["HEALTH_OK"]
    WARNING = _NODE_STATUS_CONSTANTS["HEALTH_WARNING"]
    ERROR = _NODE_STATUS_CONSTANTS["HEALTH_ERROR"]
    CRITICAL = _NODE_STATUS_CONSTANTS["HEALTH_CRITICAL"]


class NodeMode(IntEnum):
    OPERATIONAL = _NODE_STATUS_CONSTANTS["MODE_OPERATIONAL"]
    INITIALIZATION = _NODE_STATUS_CONSTANTS["MODE_INITIALIZATION"]
    MAINTENANCE = _NODE_STATUS_CONSTANTS["MODE_MAINTENANCE"]
    SOFTWARE_UPDATE = _NODE_STATUS_CONSTANTS["MODE_SOFTWARE_UPDATE"]
    OFFLINE = _NODE_STATUS_CONSTANTS["MODE_OFFLINE"]


@dataclass(frozen=True, slots=True)
class NodeStatus:
    uptime_sec: int
    health: NodeHealth = NodeHealth.OK
    mode: NodeMode = NodeMode.OPERATIONAL
    sub_mode: int = 0
    vendor_specific_status_code: int = 0

    def encode(self) -> bytes:
        return _NODE_STATUS_CODEC.encode(
            (
                self.uptime_sec,
                int(self.health),
                int(self.mode),
                self.sub_mode,
                self.vendor_specific_status_code,
            )
        )

    @classmethod
    def decode(cls, payload: bytes | bytearray) -> NodeStatus:
        uptime, health, mode, sub_mode, vendor = _NODE_STATUS_CODEC.decode(payload)
        try:
            return cls(uptime, NodeHealth(health), NodeMode(mode), sub_mode, vendor)
        except ValueError as exc:
            raise PayloadError(f"NodeStatus: mode {mode} is not defined") from exc


# --- generic (dronecan's own serialiser) -----------------------------------------------------
_DECODE_ERRORS = (ValueError, IndexError, KeyError, TypeError, AttributeError)


def dronecan_payload(value: CompoundValue) -> bytes:
    """Serialise any dronecan value (classic CAN: tail-array optimisation on)."""
    return bytes(bytes_from_bits(value._pack(tao=True)))


def dronecan_parse(spec: DataTypeSpec, payload: bytes | bytearray, request: bool = False) -> CompoundValue:
    """Deserialise with dronecan; malformed input raises PayloadError."""
    mode = ("request" if request else "response") if spec.is_service else None
    value = spec.dtype(_mode=mode) if mode else spec.dtype()
    try:
        value._unpack(bits_from_bytes(bytes(payload)), True)
    except _DECODE_ERRORS as exc:
        raise PayloadError(f"{spec.full_name}: {exc}") from exc
    return value


ParamScalar = int | float | bool | str | None  # None: the "empty" value (a read, or unknown)


def _to_value(scalar: ParamScalar, numeric: bool = False) -> CompoundValue:
    ns = dronecan.uavcan.protocol.param
    cls = ns.NumericValue if numeric else ns.Value
    if scalar is None:
        return cls(empty=ns.Empty())
    if isinstance(scalar, bool) and not numeric:
        return cls(boolean_value=int(scalar))
    if isinstance(scalar, int) and not isinstance(scalar, bool):
        return cls(integer_value=scalar)
    if isinstance(scalar, float):
        return cls(real_value=scalar)
    if isinstance(scalar, str) and not numeric:
        return cls(string_value=scalar)
    raise ValueError(f"cannot carry {scalar!r} in a {'NumericValue' if numeric else 'Value'}")


def _from_value(value: CompoundValue) -> ParamScalar:
    field = get_active_union_field(value) or next(iter(get_fields(value)))
    if field == "empty":
        return None
    raw = getattr(value, field)
    if field == "boolean_value":
        return bool(raw)
    if field == "string_value":
        return raw.decode()
    return raw


@dataclass(frozen=True, slots=True)
class GetSetRequest:
    name: str
    value: ParamScalar = None  # None reads; anything else writes
    index: int = 0  # used when name is empty

    def encode(self) -> bytes:
        ns = dronecan.uavcan.protocol.param.GetSet
        return dronecan_payload(ns.Request(index=self.index, name=self.name, value=_to_value(self.value)))

    @classmethod
    def decode(cls, payload: bytes | bytearray) -> GetSetRequest:
        v = dronecan_parse(PARAM_GETSET, payload, request=True)
        try:
            return cls(bytes(v.name).decode(), _from_value(v.value), v.index)
        except UnicodeDecodeError as exc:
            raise PayloadError(f"GetSet request: parameter name is not UTF-8: {exc}") from exc


@dataclass(frozen=True, slots=True)
class GetSetResponse:
    name: str  # empty: no such parameter
    value: ParamScalar = None
    default_value: ParamScalar = None
    min_value: int | float | None = None
    max_value: int | float | None = None

    def encode(self) -> bytes:
        ns = dronecan.uavcan.protocol.param.GetSet
        return dronecan_payload(
            ns.Response(
                name=self.name,
                value=_to_value(self.value),
                default_value=_to_value(self.default_value),
                min_value=_to_value(self.min_value, numeric=True),
                max_value=_to_value(self.max_value, numeric=True),
            )
        )

    @classmethod
    def decode(cls, payload: bytes | bytearray) -> GetSetResponse:
        v = dronecan_parse(PARAM_GETSET, payload, request=False)
        try:
            name = bytes(v.name).decode()
        except UnicodeDecodeError as exc:
            raise PayloadError(f"GetSet response: parameter name is not UTF-8: {exc}") from exc
        return cls(
            name,
            _from_value(v.value),
            _from_value(v.default_value),
            _from_value(v.min_value),
            _from_value(v.max_value),
        )
