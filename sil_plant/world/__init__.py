"""The simulated world: the plant (eq. 1), the ocean current, the thrusters, the sensors, the model error."""
