"""Degrees of freedom: the order of every 6-vector on the wire (FUNNEL's arrays, the parameter
table's per-DOF entries): x, y, z in m, φ, θ, ψ in rad, forces in N and moments in N·m."""

from __future__ import annotations

N_DOF = 6
DOF_NAMES = ("surge", "sway", "heave", "roll", "pitch", "yaw")
DOF_UNITS = ("N", "N", "N", "N·m", "N·m", "N·m")  # the generalised force of each DOF
POSE_UNITS = ("m", "m", "m", "rad", "rad", "rad")  # η, the error e and the funnel's bounds
