import os

# One torch thread per worker on a 2-core machine. (Shared helpers are in helpers.py: pytest puts
# this folder on sys.path, as it has no __init__.py.)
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
