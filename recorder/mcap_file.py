"""The two checks every MCAP reader here makes before mcap itself reads a file, for plain error messages."""

from __future__ import annotations

import io
from pathlib import Path

MAGIC = b"\x89MCAP0\r\n"  # MCAP spec: a complete file starts and ends with these 8 bytes


def file_problem(path: Path) -> str | None:
    """What is wrong with `path` as a complete MCAP file (missing, not MCAP, cut short), or None."""
    if not path.is_file():
        return f"{path} does not exist" if not path.exists() else f"{path} is not a file"
    with open(path, "rb") as stream:
        if stream.read(len(MAGIC)) != MAGIC:
            return f"{path} is not an MCAP file (it does not start with the MCAP magic bytes)"
        size = stream.seek(0, io.SEEK_END)
        stream.seek(max(size - len(MAGIC), 0))
        if size < 2 * len(MAGIC) or stream.read(len(MAGIC)) != MAGIC:
            return (
                f"{path} is truncated: it does not end with the MCAP footer (a recording cut off?); "
                f"`carpe recover {path} FIXED.mcap` rebuilds a valid file from every complete chunk"
            )
    return None
