"""adapt (see README, architecture)."""
