"""The MAVLink parameter protocol over a `ParamStore`.

PARAM_REQUEST_LIST streams every PARAM_VALUE to the requester, a few per poll; PARAM_REQUEST_READ
answers by name or by index (an unknown one gets no answer, as the spec says); PARAM_SET sets or
refuses, and either way PARAM_VALUE goes to every link with the value now held, so a refused set
echoes the old value; a STATUSTEXT says why it was refused. Besides the registry's range, the
vehicle may refuse a value it cannot fly (`validate`: e.g. a PPA_RHO_INF tighter than the
navigation supports, with the figure). Every value is sent as
MAV_PARAM_TYPE_REAL32 (see `autopilot.params_store`); a PARAM_SET of another type is refused,
since its bytes could mean two different numbers (byte-wise or C-cast).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable

from autopilot.mavlink.links import Endpoint
from autopilot.params_store import ParamStore, SetResult
from obfn_protocol.dialect import obfn as mavlink
from obfn_protocol.params import format_value

PARAMS_PER_POLL = 8
WIRE_TYPE = mavlink.MAV_PARAM_TYPE_REAL32

Send = Callable[[Endpoint, mavlink.MAVLink_message], None]


class ParamService:
    def __init__(
        self,
        store: ParamStore,
        send: Send,
        broadcast: Callable[[mavlink.MAVLink_message], None],
        announce: Callable[[int, str], None],
        changed: Callable[[SetResult], None],
        validate: Callable[[str, float], str] | None = None,
    ) -> None:
        self.store = store
        self._validate = validate
        self._send = send
        self._broadcast = broadcast
        self._announce = announce
        self._changed = changed
        self._queue: deque[tuple[Endpoint, int]] = deque()  # (endpoint, index) still to send

    @property
    def pending(self) -> int:
        """PARAM_VALUEs of a list request still to send."""
        return len(self._queue)

    def value_message(self, index: int) -> mavlink.MAVLink_param_value_message:
        d = self.store.registry[index]
        return mavlink.MAVLink_param_value_message(
            d.name.encode(), self.store.raw(index), WIRE_TYPE, len(self.store), index
        )

    def request_list(self, endpoint: Endpoint) -> None:
        self._queue = deque(e for e in self._queue if e[0] != endpoint)  # a new request restarts
        self._queue.extend((endpoint, i) for i in range(len(self.store)))

    def request_read(self, endpoint: Endpoint, msg: mavlink.MAVLink_param_request_read_message) -> None:
        index = msg.param_index if msg.param_index >= 0 else self.store.index_of(msg.param_id)
        if 0 <= index < len(self.store):
            self._send(endpoint, self.value_message(index))

    def set(self, msg: mavlink.MAVLink_param_set_message) -> None:
        name = msg.param_id
        index = self.store.index_of(name)
        if index < 0:
            self._announce(mavlink.MAV_SEVERITY_WARNING, f"PARAM_SET: unknown parameter {name!r}")
            return
        if msg.param_type != WIRE_TYPE:
            result = SetResult(
                False, self.store.raw(index), f"{name}: send as REAL32 (type 9), got type {msg.param_type}"
            )
        elif (
            self.store.check(self.store.registry[index], float(msg.param_value)) == ""
            and self._validate is not None
            and (reason := self._validate(name, float(msg.param_value)))
        ):
            result = SetResult(False, self.store.raw(index), reason)
        else:
            result = self.store.set(name, msg.param_value)
        self._broadcast(self.value_message(index))
        if not result.ok:
            self._announce(mavlink.MAV_SEVERITY_WARNING, f"Refused {result.reason}")
            return
        d = self.store.registry[index]
        if d.reboot_required:
            self._announce(
                mavlink.MAV_SEVERITY_NOTICE,
                f"{d.name} = {format_value(d, result.value)} takes effect after restart",
            )
        self._changed(result)

    def poll(self) -> None:
        for _ in range(min(PARAMS_PER_POLL, len(self._queue))):
            endpoint, index = self._queue.popleft()
            self._send(endpoint, self.value_message(index))
