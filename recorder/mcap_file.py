"""The two checks every MCAP reader here makes before mcap itself reads a file, for plain error messages."""

from __future__ import annotations

import io
import struct
from pathlib import Path

import zstandard
from google.protobuf.message import DecodeError
from mcap.exceptions import McapError
from mcap.stream_reader import CRCValidationError

MAGIC = b"\x89MCAP0\r\n"  # MCAP spec: a complete file starts and ends with these 8 bytes

# What decoding a damaged chunk raises, and nothing else: mcap's own errors (its CRC check's is a ValueError of
# its own), zstd's, and lz4's, which is a bare RuntimeError (lz4.frame has no error type of its own).
DAMAGED_CHUNK_ERRORS: tuple[type[Exception], ...] = (McapError, CRCValidationError, zstandard.ZstdError, RuntimeError)

# What reading a damaged file raises anywhere, beyond its chunks: records cut short or with impossible lengths
# (struct.error, EOFError), strings that are not UTF-8, protobuf messages that do not parse. A reader turns
# these, and only these, into an error that names `carpe recover`; anything else is a bug of carpe's.
DAMAGED_FILE_ERRORS: tuple[type[Exception], ...] = (
    *DAMAGED_CHUNK_ERRORS,
    struct.error,
    EOFError,
    UnicodeDecodeError,
    DecodeError,
)


def damaged_file(path: Path, error: Exception) -> str:
    """The one-line message for a file that raised one of DAMAGED_FILE_ERRORS while being read."""
    detail = str(error).strip().splitlines()[0] if str(error).strip() else ""
    what = f"{type(error).__name__}: {detail}" if detail else type(error).__name__
    return (
        f"{path} is damaged ({what}); `carpe recover {path} FIXED.mcap` rebuilds a valid file from every intact chunk"
    )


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
