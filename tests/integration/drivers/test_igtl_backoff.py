"""The OpenIGTLink source against a server that accepts and closes at once (the imaging cable
pulled on the scanner's side): it reconnects with a backoff, not in a busy loop (it made
~1,600 connections a second on the real-time loop)."""

from __future__ import annotations

import asyncio

from drivers.imaging.igtl import IgtlSource
from niuts_daemon.devices import plane_spec
from tests.integration.drivers.test_imaging import plane


async def test_a_server_that_accepts_and_closes_at_once_is_retried_with_a_backoff():
    accepts = 0

    async def slam(reader, writer):
        nonlocal accepts
        accepts += 1
        writer.close()

    server = await asyncio.start_server(slam, "127.0.0.1", 0)
    port = server.sockets[0].getsockname()[1]
    p = plane({"backend": "igtl", "port": port, "reconnect_s": 0.2})
    src = IgtlSource(p.source, plane_spec(p, 0))
    try:
        await src.connect()
        await asyncio.sleep(1.5)
        # 10, 20, 40, 80, 160 ms, then every 200 ms: about 10 in 1.5 s (a busy loop: thousands)
        assert 3 <= accepts <= 15, accepts
        assert src.state.value != "closed"
    finally:
        await src.close()
        server.close()
        await server.wait_closed()
