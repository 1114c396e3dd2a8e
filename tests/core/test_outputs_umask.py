"""Output files follow the user's umask: mode 0666 & ~umask, as a plain ``open(path, "w")`` gives,
however they are written (pbts_drake/core/outputs.py), the atomic writes' temporary files included."""

import os
import stat

import pytest

from pbts_drake.core.outputs import OpenForAppend, OpenNew, PrepareRunFolder, ReplaceFile, WriteAtomically


@pytest.fixture(params=[0o022, 0o002, 0o077], ids=lambda mask: f"umask{mask:03o}")
def umask(request):
    previous = os.umask(request.param)
    try:
        yield request.param
    finally:
        os.umask(previous)


def _mode(path):
    return stat.S_IMODE(os.lstat(path).st_mode)


def _write_each_way(folder):
    """The files each writer of pbts_drake.core.outputs makes in ``folder``, by name."""
    with OpenNew(folder / "new.csv") as f:
        f.write("a,b\n")
    with OpenNew(folder / "new.bin", binary=True) as f:
        f.write(b"\x00")
    with OpenForAppend(folder / "log.csv") as f:
        f.write("row\n")
    ReplaceFile(folder / "replaced.png", b"png")
    WriteAtomically(folder / "summary.json", "{}")
    WriteAtomically(folder / "model.pt", b"weights")
    (folder / "earlier.json").write_text("old")
    os.chmod(folder / "earlier.json", 0o600)
    WriteAtomically(folder / "earlier.json", "new")  # replaced by a new file: the umask's mode, not the old one
    return ["new.csv", "new.bin", "log.csv", "replaced.png", "summary.json", "model.pt", "earlier.json"]


def test_every_writer_gives_a_plain_opens_mode(tmp_path, umask):
    folder = PrepareRunFolder(tmp_path / "run", [])
    with open(folder / "plain.txt", "w") as f:
        f.write("plain")
    expected = 0o666 & ~umask
    assert _mode(folder / "plain.txt") == expected
    names = _write_each_way(folder)
    assert {name: oct(_mode(folder / name)) for name in names} == {name: oct(expected) for name in names}
    assert sorted(p.name for p in folder.iterdir()) == sorted(names + ["plain.txt"])  # no temporary left


def test_a_failed_atomic_write_leaves_no_temporary(tmp_path, umask):
    class Unwritable:
        pass

    with pytest.raises(TypeError):
        WriteAtomically(tmp_path / "out.json", Unwritable())  # neither str nor bytes: the write fails
    assert list(tmp_path.iterdir()) == []
