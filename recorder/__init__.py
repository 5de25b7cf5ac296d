"""recorder (see README, architecture)."""
