"""replay (see README, architecture)."""
