"""MAVSDK (PyPI `mavsdk`, the native binding: libcmavsdk in the wheel, no mavsdk_server, offline)
against the real `obfn-autopilot` process (`tests/interop_support.py`), on a udpout link like the
API link (127.0.0.1:14540, MAVSDK's default) but on a port of its own.

Issue 6: MAVSDK encodes integer parameters byte-wise for a generic autopilot, pymavlink and MAVProxy
C-cast them. This vehicle sends every parameter as MAV_PARAM_TYPE_REAL32 (exact for its integers)
and advertises the C-cast encoding in AUTOPILOT_VERSION. So MAVSDK sees each integer parameter as a
float: its float calls read and set it exactly (shown here for an integer and a real parameter,
then read back over pymavlink), and its int calls end in MAVSDK's WRONG_TYPE, the value having come
as REAL32 (also shown: the representation's cost, which the README should state).
"""

from __future__ import annotations

from pathlib import Path

import pytest
from interop_support import START_TIMEOUT_S, read_param, real_autopilot
from mavsdk import ComponentType, Configuration, Mavsdk
from mavsdk.plugins.param import Param, ParamError, ParamResult

from autopilot.params_store import ParamStore
from obfn_protocol import params as P


def test_mavsdk_reads_and_sets_an_integer_and_a_real_parameter(tmp_path: Path) -> None:
    defaults = ParamStore()
    assert defaults.get(P.FS_GCS_ENABLE) == 0 and defaults.get(P.FI_TAU) == 5.0
    with real_autopilot(tmp_path) as vehicle:
        sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
        try:
            assert int(sdk.add_any_connection(f"udpin://127.0.0.1:{vehicle.client_port}")) == 0  # SUCCESS
            system = sdk.first_autopilot(START_TIMEOUT_S)  # waits for the vehicle's HEARTBEAT
            assert system is not None and system.has_autopilot()
            param = Param(system)
            assert param.get_param_float("FS_GCS_ENABLE") == 0.0  # an integer parameter (0..3)
            assert param.get_param_float("FI_TAU") == 5.0  # a real one
            param.set_param_float("FS_GCS_ENABLE", 2.0)  # raises ParamError unless the vehicle confirms it
            param.set_param_float("FI_TAU", 2.5)
            assert param.get_param_float("FS_GCS_ENABLE") == 2.0 and param.get_param_float("FI_TAU") == 2.5
            with pytest.raises(ParamError) as refused:
                param.get_param_int("FS_GCS_ENABLE")
            assert refused.value.result is ParamResult.WRONG_TYPE  # REAL32 on the wire, as advertised
            listed = param.get_all_params()
            assert not listed.int_params and len(listed.float_params) == len(defaults)
            assert {p.name: p.value for p in listed.float_params}["FS_GCS_ENABLE"] == 2.0
        finally:
            sdk.destroy()
        assert read_param(vehicle.station, "FS_GCS_ENABLE") == 2.0  # what pymavlink (C-cast) reads
        assert read_param(vehicle.station, "FI_TAU") == 2.5
        vehicle.stop()
    kept = ParamStore()
    kept.load_file(vehicle.param_file)
    assert kept.get(P.FS_GCS_ENABLE) == 2 and kept.get(P.FI_TAU) == 2.5
