"""The plant's I/O: the sensor link, the ESC nodes on the CAN bus, the lockstep clock gate, emulated command timing."""
