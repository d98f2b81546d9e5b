# ---- Zenoh on loopback: a router on a free port, client sessions (services/common/bus.py) ----
import socket

import pytest


def free_loopback_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago (bind to port 0, read, close)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def loopback_endpoint():
    """A factory of ``tcp/127.0.0.1:<free port>`` endpoints."""
    return lambda: f"tcp/127.0.0.1:{free_loopback_port()}"


@pytest.fixture(scope="session")
def zenoh_router():
    """A router session (scouting off) on ``tcp/127.0.0.1:<free port>``; yields that endpoint."""
    from services.common.bus import open_router

    endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
    router = open_router(endpoint)
    try:
        yield endpoint
    finally:
        router.close()


@pytest.fixture
def zenoh_client(zenoh_router):
    """A client session connected to :func:`zenoh_router`, closed after the test."""
    from services.common.bus import open_session

    session = open_session(mode="client", connect=(zenoh_router,))
    try:
        yield session
    finally:
        session.close()
