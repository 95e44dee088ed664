"""risnoma."""
