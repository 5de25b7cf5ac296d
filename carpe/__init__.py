"""carpe: follow one person through a crowd."""

__version__ = "0.1.0"
