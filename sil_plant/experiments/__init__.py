"""Experiments: the paper's campaign, the demo, the paper's CLI, the feasibility sweep."""
