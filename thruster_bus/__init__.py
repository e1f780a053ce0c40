"""CAN transport and the DroneCAN thruster protocol, both sides (command sender and ESC node).

Modules (each one job):
    nodes      node ids (autopilot 10, ESCs 20..27), priorities, rates, time-outs
    bus        BusConfig / open_bus: socketcan vcan0, udp_multicast 239.74.163.2 (hop_limit 0), virtual
    codec      a DroneCAN v0 payload codec compiled from dronecan's parsed DSDL (bit-exact with it)
    messages   RawCommand, esc.Status, NodeStatus, param.GetSet as typed records
    transport  framing (dronecan Transfer), reassembly, bad input counted per RxError kind
    health     PX4-style motor-failure detection: ThrusterHealth flags, allocator weights
    commander  the autopilot side: ThrusterCommander (send, poll, weights, fault injection)
    esc_node   the plant side: EscBackend protocol, SimulatedEscs (eight ESC nodes)
    recorder   whole-bus logging with python-can's rotating logger (candump .log)
    decode     `python -m thruster_bus.decode LOG|--live`: print a log or a bus as DroneCAN

This package knows no vehicle dynamics and never imports sil_plant; sil_plant/io/escs.py adapts the
plant's ThrusterBank to `esc_node.EscBackend`.
"""
