"""A throw-away PostgreSQL server for the tests: ``initdb`` in a temporary folder, the server on a
Unix socket in that folder (no TCP port), stopped and removed afterwards.

PostgreSQL refuses to run as root: as root, the server runs as the ``postgres`` user (Debian's
package creates it) or ``nobody``, through ``runuser``. The fixture is skipped, with the reason,
where there is no PostgreSQL server binary, no psycopg2 driver, or no user to run it as.

Use: ``from postgres_fixture import postgres  # noqa: F401`` in a test file, then a test takes
``postgres`` and calls ``postgres.new_database("name")`` for a database URL of its own.
"""

from __future__ import annotations

import glob
import os
import pwd
import shutil
import subprocess
import tempfile
from dataclasses import dataclass
from pathlib import Path

import pytest

#: Where Debian's packages put the server's programs (not on PATH).
_DEBIAN_BINDIRS = "/usr/lib/postgresql/*/bin"


def find_bindir() -> Path | None:
    """The folder of ``initdb``, ``pg_ctl`` and ``postgres``: on PATH, else Debian's newest."""
    found = shutil.which("initdb")
    if found and shutil.which("pg_ctl"):
        return Path(os.path.realpath(found)).parent
    def version(folder: str) -> int:
        name = Path(folder).parent.name
        return int(name) if name.isdigit() else 0

    for folder in sorted(glob.glob(_DEBIAN_BINDIRS), key=version, reverse=True):
        if all((Path(folder) / name).is_file() for name in ("initdb", "pg_ctl", "postgres")):
            return Path(folder)
    return None


def _server_user() -> str | None:
    """The user to run the server as: None for the current one (not root), else postgres or nobody."""
    if os.geteuid() != 0:
        return None
    for name in ("postgres", "nobody"):
        try:
            pwd.getpwnam(name)
            return name
        except KeyError:
            continue
    return ""


@dataclass
class PostgresServer:
    folder: Path
    bindir: Path
    user: str | None

    @property
    def socket_dir(self) -> Path:
        return self.folder

    def url(self, database: str = "postgres") -> str:
        return f"postgresql+psycopg2://pbts@/{database}?host={self.socket_dir}"

    def new_database(self, name: str) -> str:
        """Creates the database ``name`` and returns its SQLAlchemy URL."""
        import psycopg2

        connection = psycopg2.connect(dbname="postgres", user="pbts", host=str(self.socket_dir))
        try:
            connection.autocommit = True
            with connection.cursor() as cursor:
                cursor.execute(f'CREATE DATABASE "{name}"')
        finally:
            connection.close()
        return self.url(name)


def _as_user(user: str | None, argv: list[str]) -> list[str]:
    return argv if user is None else ["runuser", "-u", user, "--", *argv]


@pytest.fixture(scope="module")
def postgres():
    """A running PostgreSQL server (see the module docstring) for the tests of one module."""
    pytest.importorskip("psycopg2", reason="psycopg2 (the PostgreSQL driver, pip install psycopg2-binary) is missing")
    bindir = find_bindir()
    if bindir is None:
        pytest.skip("no PostgreSQL server (initdb, pg_ctl) on PATH or in /usr/lib/postgresql/*/bin: "
                    "apt-get install postgresql (scripts/install-system-deps.sh does)")
    user = _server_user()
    if user == "" or (user is not None and shutil.which("runuser") is None):
        pytest.skip("running as root with no user to run PostgreSQL as (postgres or nobody) or no runuser")
    # Not under pytest's tmp_path: its parents are private to root. Short, for the socket's path.
    folder = Path(tempfile.mkdtemp(prefix="pbts-pg-"))
    data = folder / "data"
    if user is not None:
        entry = pwd.getpwnam(user)
        os.chown(folder, entry.pw_uid, entry.pw_gid)
    try:
        subprocess.run(_as_user(user, [str(bindir / "initdb"), "-D", str(data), "-U", "pbts", "-A", "trust",
                                       "--no-sync", "-E", "UTF8", "--locale", "C"]),
                       check=True, capture_output=True, text=True, timeout=120)
        options = f"-k {folder} -c listen_addresses='' -c fsync=off -c synchronous_commit=off -c max_connections=50"
        subprocess.run(_as_user(user, [str(bindir / "pg_ctl"), "-D", str(data), "-l", str(folder / "server.log"),
                                       "-o", options, "-w", "-t", "60", "start"]),
                       check=True, capture_output=True, text=True, timeout=90)
    except (subprocess.CalledProcessError, subprocess.TimeoutExpired) as e:
        log = (folder / "server.log").read_text() if (folder / "server.log").is_file() else ""
        shutil.rmtree(folder, ignore_errors=True)
        pytest.fail(f"could not start PostgreSQL from {bindir}: {getattr(e, 'stderr', '') or e}\n{log}")
    server = PostgresServer(folder, bindir, user)
    try:
        yield server
    finally:
        subprocess.run(_as_user(user, [str(bindir / "pg_ctl"), "-D", str(data), "-m", "immediate", "-w", "stop"]),
                       capture_output=True, timeout=60)
        shutil.rmtree(folder, ignore_errors=True)
