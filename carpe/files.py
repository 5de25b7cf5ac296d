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


class OutputExistsError(FileExistsError):
    """The output appeared, or was there, when the finished temporary was to take its name (overwrite=False)."""


def partial_name(out: Path) -> Path:
    """A hidden name beside `out` that never looks like a finished output."""
    return out.with_name(f".{out.name}.{secrets.token_hex(6)}.partial")


@contextmanager
def atomic_output(out: str | Path, *, overwrite: bool) -> Iterator[Path]:
    """Yield a temporary path beside `out` (not yet created) for the block to write a file or a folder at; when the
    block ends without an error, what it wrote is synced to disk and renamed to `out`.

    overwrite=False refuses an `out` that exists when the rename comes (it may have appeared while the block ran)
    with OutputExistsError; for a folder, an empty one counts as free. overwrite=True replaces a file (a folder is
    never replaced)."""
    out = Path(out)
    temporary = partial_name(out)
    try:
        yield temporary
        folder = temporary.is_dir()
        for path in sorted(temporary.rglob("*")) if folder else [temporary]:
            if path.is_file():
                _sync(path)
        _publish(temporary, out, overwrite, folder)
    except BaseException:
        if temporary.is_dir():
            shutil.rmtree(temporary, ignore_errors=True)
        else:
            temporary.unlink(missing_ok=True)
        raise
    _sync_folder(out.parent)


def _publish(temporary: Path, out: Path, overwrite: bool, folder: bool) -> None:
    if folder:
        # rename() replaces an empty folder and refuses a non-empty one (and any file) by itself.
        if out.exists() and not out.is_dir():
            raise OutputExistsError(f"{out} exists and is not a folder")
        try:
            os.rename(temporary, out)
        except OSError as error:
            if out.is_dir() and any(out.iterdir()):
                raise OutputExistsError(f"{out} exists and is not empty") from error
            raise
        return
    if overwrite:
        os.replace(temporary, out)
        return
    try:
        os.link(temporary, out)  # unlike a rename, fails if `out` exists: no window between a check and the rename
    except FileExistsError:
        raise OutputExistsError(f"{out} exists") from None
    except OSError:  # a file system without hard links: check, then rename
        if out.exists():
            raise OutputExistsError(f"{out} exists") from None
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


def check_output(path: str | Path | None, option: str, overwrite: bool, folder: bool = False) -> None:
    """Before any work: `path` (an output of option `option`, e.g. "--decisions") can be written. One rule for every
    command: an existing output is refused unless --overwrite (a folder: unless it is empty); the folder it goes in
    must exist and be writable. Raises carpe.errors.OutputError with one line naming the option and the path."""
    from carpe.errors import OutputError

    if path is None:
        return
    out = Path(path)
    if out.exists():
        if folder and out.is_dir() and not any(out.iterdir()):
            pass  # an empty folder counts as free
        elif out.is_dir() and not folder:
            raise OutputError(f"{option} {out}: is a folder")
        elif not overwrite:
            raise OutputError(f"{option} {out}: exists (pass --overwrite to replace it)")
        elif folder:
            raise OutputError(f"{option} {out}: a folder that is not empty is never replaced")
    parent = out.parent if str(out.parent) else Path(".")
    if not parent.is_dir():
        raise OutputError(f"{option} {out}: its folder {parent} does not exist")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise OutputError(f"{option} {out}: its folder {parent} is not writable")
