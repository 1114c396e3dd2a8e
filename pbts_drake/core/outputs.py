"""Writing a run's files safely: never over an earlier run, never through a symlink, never half.

A run folder (:func:`PrepareRunFolder`) is created if needed and checked writable before anything
moves. If it holds an earlier run's files it is refused, unless ``overwrite`` is given: then those
files are removed first (a symlink is removed, never its target). New files are created with
``O_EXCL | O_NOFOLLOW`` (:func:`OpenNew`, :func:`ReplaceFile`) and appended to with ``O_NOFOLLOW``
(:func:`OpenForAppend`), so a link planted at an output path is refused or removed, never
followed; a file written whole (:func:`WriteAtomically`) goes to a temporary file that is
renamed over its name, so a reader never sees half of it. A folder made inside a run's folder
(:func:`MakeSubfolder`) is refused where a link stands in its place. A results file rewritten by
each run (:func:`WriteResultFile`) replaces an earlier file, never a link.

A full disk cuts nothing in half: :class:`LineWriter` appends whole lines only (a line that does
not fit is cut off again), and :func:`RewriteInPlace` ends a file whose new version finds no room
in the blocks the file already holds. Each error names the file (:class:`DiskWriteError`).

Every file is created with mode 0666 less the user's umask (or the folder's default ACL), as a
plain ``open(path, "w")`` would: the temporary file of :func:`WriteAtomically` too (not the 0600 of
``tempfile.mkstemp``), since it becomes the output.
"""

from __future__ import annotations

import csv
import io
import os
import secrets
from pathlib import Path
from typing import IO, Iterable, Union

#: The mode files are created with, before the umask: a plain open()'s.
FILE_MODE = 0o666


class OutputExistsError(ValueError):
    """An output path already holds something, and ``overwrite`` was not given."""


class DiskWriteError(OSError):
    """An output file could not be written (a full disk, a size limit); the message names the file
    and what it kept."""


def CheckOutputPath(path: Union[str, Path], overwrite: bool = False) -> Path:
    """Makes ``path`` free for a new file: refuses a folder, or an existing file unless ``overwrite``
    (which removes it, or the link, not its target). Its folder must exist and be writable."""
    path = Path(path)
    if path.is_symlink() or path.exists():
        if path.is_dir() and not path.is_symlink():
            raise ValueError(f"{path} is a folder, not a file: cannot write the output there")
        if not overwrite:
            kind = "a symbolic link" if path.is_symlink() else "a file"
            raise OutputExistsError(f"{path} is already {kind} (an earlier run's?); nothing was overwritten: "
                                    "give --overwrite to replace it, or another output path")
        path.unlink()
    parent = path.parent
    if not parent.is_dir():
        raise ValueError(f"cannot write {path}: the folder {parent} does not exist")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise ValueError(f"cannot write {path}: the folder {parent} is not writable")
    return path


def RefuseEarlierRun(out_dir: Union[str, Path], names: Iterable[str]) -> None:
    """Raises OutputExistsError if ``out_dir`` holds any of ``names`` (creates nothing)."""
    for name in names:
        target = Path(out_dir) / name
        if target.is_symlink() or target.exists():
            CheckOutputPath(target, overwrite=False)


def PrepareRunFolder(out_dir: Union[str, Path], names: Iterable[str], overwrite: bool = False) -> Path:
    """Creates ``out_dir`` (with its parents) and frees the run's file ``names`` in it (see
    :func:`CheckOutputPath`); raises ValueError before anything is written if it cannot."""
    out_dir = Path(out_dir)
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        raise ValueError(f"the output folder {out_dir} is a file") from None
    except OSError as e:
        raise ValueError(f"cannot create the output folder {out_dir}: {e.strerror}") from None
    names = list(names)
    if not overwrite:  # refuse before removing anything
        RefuseEarlierRun(out_dir, names)
    for name in names:
        CheckOutputPath(out_dir / name, overwrite)
    return out_dir


def OpenNew(path: Union[str, Path], binary: bool = False) -> IO:
    """Opens a new file for writing; refuses an existing file or link (never follows it)."""
    path = Path(path)
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, FILE_MODE)
    except FileExistsError:
        raise OutputExistsError(f"{path} already exists; nothing was written through it") from None
    except OSError as e:
        raise ValueError(f"cannot create {path}: {e.strerror}") from None
    return os.fdopen(fd, "wb" if binary else "w", **({} if binary else {"newline": ""}))


def OpenForAppend(path: Union[str, Path]) -> IO:
    """Opens a text file to append to (created if missing); refuses a link (never follows it)."""
    path = Path(path)
    try:
        fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT | os.O_NOFOLLOW, FILE_MODE)
    except OSError as e:
        raise ValueError(f"cannot append to {path}: {e.strerror}") from None
    return os.fdopen(fd, "a", newline="")


def ReplaceFile(path: Union[str, Path], data: bytes) -> Path:
    """Writes ``data`` as a new file at ``path``, removing what was there (a link, not its target);
    unlike :func:`WriteAtomically` it does not wait for the disk (for many small files)."""
    path = Path(path)
    path.unlink(missing_ok=True)
    try:
        with OpenNew(path, binary=True) as f:
            f.write(data)
    except OSError as e:  # a full disk: no half file is left
        path.unlink(missing_ok=True)
        raise DiskWriteError(f"cannot write {path}: {e.strerror or e}") from e
    return path


def _CreateTemporary(path: Path) -> tuple[int, Path]:
    """A new hidden file next to ``path`` (``.NAME.RANDOM.tmp``), created as :func:`OpenNew`
    creates files (mode 0666 less the umask); its descriptor and path."""
    for _ in range(100):
        temporary = path.parent / f".{path.name}.{secrets.token_hex(4)}.tmp"
        try:
            return os.open(temporary, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, FILE_MODE), temporary
        except FileExistsError:
            continue
    raise FileExistsError(f"no free temporary name next to {path}")


def WriteAtomically(path: Union[str, Path], data: Union[str, bytes]) -> Path:
    """Writes ``data`` to ``path`` whole: a temporary file in the same folder, renamed over ``path``
    (a link at ``path`` is replaced, not followed). The file's mode follows the umask, as open()'s."""
    path = Path(path)
    binary = isinstance(data, bytes)
    try:
        fd, temporary = _CreateTemporary(path)
    except OSError as e:
        raise DiskWriteError(f"cannot write {path}: {e.strerror or e}") from e
    try:
        with os.fdopen(fd, "wb" if binary else "w") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(temporary, path)
    except OSError as e:
        Path(temporary).unlink(missing_ok=True)
        raise DiskWriteError(f"cannot write {path}: {e.strerror or e}") from e
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise
    return path


def MakeSubfolder(folder: Union[str, Path], name: str) -> Path:
    """The folder ``name`` inside ``folder``, created if missing; refuses a link (or a file) in its
    place, so that what a run writes there never lands in the link's target."""
    path = Path(folder) / name
    if path.is_symlink():
        raise ValueError(f"{path} is a symbolic link (to {os.readlink(path)}): a run writes its files only into a "
                         "folder of its own; nothing was written through it: remove the link, or use another --out")
    try:
        path.mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        raise ValueError(f"{path} is a file, not a folder: use another --out") from None
    if path.is_symlink() or not path.is_dir():  # (a link planted meanwhile)
        raise ValueError(f"{path} is not a folder of the run's own: use another --out")
    return path


def CheckResultFile(path: Union[str, Path], overwrite: bool = False) -> Path:
    """Checks, before a run, that :func:`WriteResultFile` may write ``path``: not a folder, not a
    link unless ``overwrite``; creates its folder."""
    path = Path(path)
    if path.is_symlink() and not overwrite:
        raise OutputExistsError(f"{path} is a symbolic link; nothing is written through it: remove the link (or "
                                "give --overwrite, where the command has it, to replace it), or write elsewhere")
    if path.is_dir() and not path.is_symlink():
        raise ValueError(f"{path} is a folder, not a file: cannot write the output there")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise ValueError(f"cannot create the folder of {path}: {e.strerror}") from None
    return path


def WriteResultFile(path: Union[str, Path], data: Union[str, bytes], overwrite: bool = False) -> Path:
    """Writes a results file that each run rewrites (a benchmark's, an emulator's report): an
    earlier plain file is replaced whole (:func:`WriteAtomically`); a link there is refused unless
    ``overwrite`` (which replaces the link, never its target)."""
    return WriteAtomically(CheckResultFile(path, overwrite), data)


class LineWriter:
    """Appends whole lines to a file made by :func:`OpenNew`: each line goes out in one unbuffered
    write, and a line the disk refuses (in part or whole) is cut off again, so the file holds the
    complete lines written before; :class:`DiskWriteError` then names the file."""

    def __init__(self, file: IO, path: Union[str, Path]):
        self._fd, self.path = file.fileno(), Path(path)
        self._size = os.lseek(self._fd, 0, os.SEEK_END)
        self.lines = 0

    def WriteRow(self, values: Iterable) -> None:
        """One CSV row, as csv.writer writes it (with its line end)."""
        text = io.StringIO()
        csv.writer(text).writerow(values)
        self.WriteLine(text.getvalue())

    def WriteLine(self, line: str) -> None:
        data = line.encode()
        try:
            view = memoryview(data)
            while view:
                view = view[os.write(self._fd, view):]
        except OSError as e:
            os.ftruncate(self._fd, self._size)
            raise DiskWriteError(f"cannot write {self.path}: {e.strerror}; the {self.lines} whole "
                                 "lines before are kept") from None
        self._size += len(data)
        self.lines += 1


def RewriteInPlace(path: Union[str, Path], data: str, fallback: str) -> Path:
    """Rewrites a small file ``path`` where :func:`WriteAtomically` found no room: in the blocks the
    file already holds (no new ones), padded with spaces to its length; ``data`` if it fits, else
    ``fallback`` (a shorter version), else :class:`DiskWriteError`. A last resort: a reader may see
    it half-written."""
    path = Path(path)
    fd = os.open(path, os.O_WRONLY | os.O_NOFOLLOW)
    try:
        room = max(os.fstat(fd).st_size, os.fstat(fd).st_blocks * 512)
        for text in (data, fallback):
            encoded = text.encode()
            if len(encoded) <= room:
                padded = encoded + b" " * (os.fstat(fd).st_size - len(encoded))
                os.pwrite(fd, padded, 0)
                os.ftruncate(fd, len(padded))
                return path
    except OSError as e:
        raise DiskWriteError(f"cannot write {path}: {e.strerror}") from None
    finally:
        os.close(fd)
    raise DiskWriteError(f"cannot write {path}: no room left for its {len(fallback.encode())} bytes")


#: The files of a servo run's folder (an earlier run's are refused unless it is overwritten).
RUN_FILES = ("trajectory.csv", "summary.json", "deviations.png")
#: The files of ``pbts render``'s folder.
RENDER_FILES = ("raw.png", "tactile.png", "markers.csv")
