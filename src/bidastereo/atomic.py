"""Atomic file output: every writer of :mod:`bidastereo.io` goes through :class:`AtomicFile`.

A writer fills a temporary file in the destination's folder and, once it is complete, renames it
onto the destination with :func:`os.replace` (atomic on POSIX and Windows when both names are on
one file system). A failed or interrupted write deletes the temporary file, so a reader never
sees a partial output and an existing file is never half overwritten. A signal's exception that
lands where no ``try`` of :class:`AtomicFile` sees it still leaves no file: the process deletes
its unfinished temporary files when it exits.
"""

from __future__ import annotations

import atexit
import os
import re
import secrets
from collections.abc import Collection
from pathlib import Path
from types import TracebackType

from .errors import InputError, OutputExistsError

#: ``str`` or any :class:`os.PathLike` naming a file.
PathLike = str | os.PathLike[str]


#: What :meth:`AtomicFile.open` names its files.
_TEMPORARY_NAME = re.compile(r"\.(?P<stem>.+)\.[0-9a-f]{12}\.tmp(\.[^.]+)?")

#: The temporary files that no :meth:`AtomicFile.commit` or :meth:`AtomicFile.discard` has
#: finished with, each with the id of the process that created it.
_UNFINISHED: dict[Path, int] = {}


@atexit.register
def _remove_unfinished_temporaries() -> None:
    """At interpreter exit, delete the temporary files this process created and left unfinished.

    Ctrl-C's exception can land outside every ``try`` of :class:`AtomicFile`: as ``__exit__`` is
    being called, or inside a run-time type checker's wrapper around one of its methods. The file
    such an exception leaves goes here. A forked child skips the files of its parent.
    """
    for path, process in list(_UNFINISHED.items()):
        if process == os.getpid():
            path.unlink(missing_ok=True)
            _UNFINISHED.pop(path, None)


def check_output_path(path: Path, *, overwrite: bool) -> None:
    """Raise unless ``path`` is writable: its folder exists; it is absent, or ``overwrite``."""
    if not path.parent.is_dir():
        raise InputError(f"cannot write '{path}': the folder '{path.parent}' does not exist")
    if path.is_dir():
        raise InputError(f"cannot write '{path}': it is a folder")
    if path.exists() and not overwrite:
        raise OutputExistsError(f"'{path}' exists already; pass overwrite=True to replace it", cli_hint="--overwrite")


class AtomicFile:
    """A temporary file next to ``path`` that becomes ``path`` on :meth:`commit`.

    Used as a context manager, it creates the temporary file when the block is entered,
    commits when the block ends normally and discards the temporary file when the block
    raises. Without ``with``, call :meth:`open` first. The temporary name starts with a dot and
    keeps the destination's extension, so encoders that pick a format from the name (OpenCV)
    still work.

    The constructor only checks the destination: a temporary file created there would leak
    if a signal (Ctrl-C) arrived between the constructor and the ``with`` block.
    """

    def __init__(self, path: PathLike, *, overwrite: bool = False) -> None:
        self.path = Path(path)
        self.overwrite = overwrite
        check_output_path(self.path, overwrite=overwrite)
        self._temporary: Path | None = None
        self._finished = False

    @property
    def temporary_path(self) -> Path:
        """The temporary file to fill; it exists once the ``with`` block (or :meth:`open`) began."""
        if self._temporary is None:
            raise InputError(f"the output '{self.path}' has no temporary file yet: enter its `with` block or call open()")
        return self._temporary

    def open(self) -> Path:
        """Create the empty, uniquely named temporary file (mode from the umask); returns its path."""
        if self._finished:
            raise InputError(f"the output '{self.path}' was already committed or discarded")
        while self._temporary is None:
            # Absolute, so that the record still names it after a change of working folder.
            name = f".{self.path.stem}.{secrets.token_hex(6)}.tmp{self.path.suffix}"
            candidate = self.path.absolute().with_name(name)
            _UNFINISHED[candidate] = os.getpid()  # before the file exists: no moment it is unrecorded
            try:
                os.close(os.open(candidate, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o666))
                self._temporary = candidate
            except FileExistsError:  # another file's name: not ours to delete
                _UNFINISHED.pop(candidate, None)
                continue
            except BaseException:
                # An interrupt raised just after the file was created must not leave it behind;
                # the random name is this call's own, so nothing else is deleted.
                candidate.unlink(missing_ok=True)
                _UNFINISHED.pop(candidate, None)
                raise
        return self._temporary

    def commit(self) -> Path:
        """Flush the temporary file to disk and rename it onto the destination; returns it."""
        if self._finished:
            raise InputError(f"the output '{self.path}' was already committed or discarded")
        try:
            if self.path.exists() and not self.overwrite:
                raise OutputExistsError(
                    f"'{self.path}' appeared while it was being written; it was left untouched"
                )
            descriptor = os.open(self.temporary_path, os.O_RDONLY)
            try:
                os.fsync(descriptor)
            finally:
                os.close(descriptor)
            os.replace(self.temporary_path, self.path)
            _UNFINISHED.pop(self.temporary_path, None)
        except BaseException:
            self.discard()
            raise
        self._finished = True
        return self.path

    def discard(self) -> None:
        """Delete the temporary file, if any; the destination is left as it was."""
        self._finished = True
        if self._temporary is not None:
            self._temporary.unlink(missing_ok=True)
            _UNFINISHED.pop(self._temporary, None)

    def __enter__(self) -> AtomicFile:
        try:
            self.open()
        except BaseException:  # `with` calls no __exit__ when __enter__ raises
            self.discard()
            raise
        return self

    def __exit__(
        self,
        exception_type: type[BaseException] | None,
        exception: BaseException | None,
        traceback: TracebackType | None,
    ) -> None:
        if exception_type is None:
            self.commit()
        else:
            self.discard()


def remove_stale_temporaries(folder: PathLike, stems: Collection[str] | None = None) -> list[Path]:
    """Delete the temporary files that :class:`AtomicFile` left in ``folder`` when a process was killed.

    Only names of its own pattern (``.STEM.<12 hex digits>.tmp.EXT``) are touched, and with
    ``stems`` only those of destinations named ``STEM.EXT`` for a ``STEM`` in it; returns them.
    Call it only when no other process is writing into ``folder`` (files of those stems).
    """
    removed = []
    for path in Path(folder).glob(".*.tmp*"):
        match = _TEMPORARY_NAME.fullmatch(path.name)
        if match and (stems is None or match["stem"] in stems) and path.is_file():
            path.unlink(missing_ok=True)
            removed.append(path)
    return removed


def write_bytes_atomically(path: PathLike, data: bytes, *, overwrite: bool = False) -> Path:
    """Write ``data`` to ``path`` atomically; returns the path written."""
    with AtomicFile(path, overwrite=overwrite) as output:
        output.temporary_path.write_bytes(data)
    return output.path
