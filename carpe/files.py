"""Writing an output so that a reader never sees half of it: one helper for every file and folder carpe writes.

The output is written under a temporary name in the same folder (so the final rename is atomic), flushed to
disk, and only then given its name. If the block fails, the temporary is removed and nothing that looks
complete is left. The caller chooses whether an existing output is replaced or refused.
"""

from __future__ import annotations

import os
import secrets
import shutil
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path


def partial_name(out: Path) -> Path:
    """A hidden name beside `out` that never looks like a finished output."""
    return out.with_name(f".{out.name}.{secrets.token_hex(6)}.partial")


@contextmanager
def atomic_output(out: str | Path, *, overwrite: bool, folder: bool = False) -> Iterator[Path]:
    """Yield a temporary path beside `out` to write (a file, or with `folder=True` a folder that exists); when the
    block ends without an error, its data is synced to disk and it is renamed to `out`.

    overwrite=False refuses an `out` that exists when the rename comes (it may have appeared while the block ran)
    with FileExistsError; an empty folder counts as free. overwrite=True replaces a file (never a folder)."""
    out = Path(out)
    temporary = partial_name(out)
    if folder:
        temporary.mkdir()
    try:
        yield temporary
        if folder:
            for path in sorted(temporary.rglob("*")):
                if path.is_file():
                    _sync(path)
        else:
            _sync(temporary)
        _publish(temporary, out, overwrite, folder)
    except BaseException:
        if folder:
            shutil.rmtree(temporary, ignore_errors=True)
        else:
            temporary.unlink(missing_ok=True)
        raise
    _sync_folder(out.parent)


def _publish(temporary: Path, out: Path, overwrite: bool, folder: bool) -> None:
    if folder:
        # rename() replaces an empty folder and refuses a non-empty one (and any file) by itself.
        if out.exists() and not out.is_dir():
            raise FileExistsError(f"{out} exists and is not a folder")
        try:
            os.rename(temporary, out)
        except OSError as error:
            if out.is_dir() and any(out.iterdir()):
                raise FileExistsError(f"{out} exists and is not empty") from error
            raise
        return
    if overwrite:
        os.replace(temporary, out)
        return
    try:
        os.link(temporary, out)  # unlike a rename, fails if `out` exists: no window between a check and the rename
    except FileExistsError:
        raise FileExistsError(f"{out} exists") from None
    except OSError:  # a file system without hard links: check, then rename
        if out.exists():
            raise FileExistsError(f"{out} exists") from None
        os.replace(temporary, out)
        return
    temporary.unlink()


def _sync(path: Path) -> None:
    with open(path, "rb") as handle:
        os.fsync(handle.fileno())


def _sync_folder(folder: Path) -> None:
    """The rename itself is on disk (a folder's entries are synced through the folder)."""
    try:
        descriptor = os.open(folder, os.O_RDONLY)
    except OSError:
        return  # a platform that cannot open folders: the rename is still atomic, only not yet durable
    try:
        os.fsync(descriptor)
    finally:
        os.close(descriptor)
