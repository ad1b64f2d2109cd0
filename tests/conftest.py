import os
import sys

# Tests import the counter env as a plain module; keep one thread per worker on a 2-core machine.
sys.path.insert(0, os.path.dirname(__file__))
os.environ.setdefault("OMP_NUM_THREADS", "1")


import pytest  # noqa: E402


@pytest.fixture(scope="session")
def postgres_url():
    """A real PostgreSQL server for this test session (see postgres_server.py); skips only where none can run."""
    from postgres_server import postgres_server, server_binaries

    if server_binaries() is None:
        pytest.skip(
            "no PostgreSQL server binaries (initdb, pg_ctl) on this machine; `.ci/run` installs the postgresql package"
        )
    with postgres_server() as url:
        yield url
