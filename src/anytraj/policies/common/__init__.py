"""Building blocks that more than one method's network uses (no method's knowledge in here)."""
