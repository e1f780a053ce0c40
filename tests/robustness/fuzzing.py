"""The fuzz tests' hypothesis settings and seeds, written once (test_fuzz_*.py)."""

from __future__ import annotations

import random

from hypothesis import HealthCheck, settings
from hypothesis import strategies as st

# Each example is a run of inputs drawn from one seeded RNG (a long sequence is more than
# hypothesis's entropy buffer holds); hypothesis picks and reports the seeds.
SEEDS = st.integers(0, 2**64 - 1).map(random.Random)


def ci_settings(max_examples: int) -> settings:
    """Deterministic fuzzing for CI: derandomized (the same examples every run), no example
    database, no deadline (a loaded host must not fail a test), slow examples allowed."""
    return settings(
        derandomize=True,
        deadline=None,
        database=None,
        max_examples=max_examples,
        suppress_health_check=[HealthCheck.too_slow],
    )
