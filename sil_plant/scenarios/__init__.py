"""Scenarios: the plant's world files, the suite's scenario files (one schema), the runner and its metrics."""
