"""`dexstudio serve` keeps an idle HTTP connection open longer than its clients' pools do
(httpx: 5 s), so a client never sends on a connection the server is closing."""

from __future__ import annotations

import http.client
import time

import pytest

from backend.commands.serve import KEEP_ALIVE_S
from tests.helpers.server import Server

pytestmark = pytest.mark.server


def test_an_idle_connection_outlives_the_clients_expiry(tmp_path):
    assert KEEP_ALIVE_S > 5.0  # httpx's keepalive_expiry (backend.client, the tests)
    server = Server(tmp_path / "keepalive.sqlite").wait_ready()
    try:
        conn = http.client.HTTPConnection("127.0.0.1", server.port, timeout=30)
        conn.request("GET", "/api/health")
        first = conn.getresponse()
        first.read()
        assert first.status == 200
        sock = conn.sock
        time.sleep(6.0)  # idle past uvicorn's default keep-alive (5 s), well within ours
        conn.request("GET", "/api/health")
        second = conn.getresponse()
        second.read()
        # Answered on the same connection: the server had not closed it.
        assert second.status == 200 and conn.sock is sock
        conn.close()
    finally:
        server.stop()
