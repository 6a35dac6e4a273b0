"""A CAN bus that other processes on this machine can join, and nobody else.

python-can-remote's server (the ``remote`` interface of python-can) shares one
in-process python-can ``virtual`` channel over a websocket. Its own default is to listen
on every interface (0.0.0.0), which would expose the bus to the network; this server
listens on 127.0.0.1 only. The one channel format for joining it is
``ws://127.0.0.1:PORT/`` with ``interface = "remote"`` (``channel_url``).

Used by ``piezo-ilc sim --serve-bus PORT`` and ``piezo-ilc lab`` (docs/operator.md,
"A simulated lab").
"""

from __future__ import annotations

import sys
import threading
from typing import Any

LOOPBACK_HOST = "127.0.0.1"
DEFAULT_BUS_PORT = 54701  # python-can-remote's own default port
SERVER_STOP_TIMEOUT_S = 5.0  # serve_forever polls every 0.5 s; a stop waits for that


def channel_url(port: int) -> str:
    """The python-can channel of the bus served on ``port`` (interface ``remote``)."""
    return f"ws://{LOOPBACK_HOST}:{port}/"


class LoopbackBusServer:
    """python-can-remote's server for a ``virtual`` channel, bound to 127.0.0.1.

    Every process that opens ``can.Bus(interface="remote", channel=self.url)`` is on
    the same bus as the buses of this process that open ``interface="virtual"`` on
    ``self.channel``. ``port`` 0 takes a free port (``self.port`` says which). Raises
    OSError when the port is taken. Use as a context manager, or call ``close``.
    """

    def __init__(self, channel: str, port: int = DEFAULT_BUS_PORT) -> None:
        from can_remote.server import RemoteServer

        class QuietServer(RemoteServer):  # type: ignore[misc]
            """Quiet about a client that vanishes (a killed process): not an error here."""

            def handle_error(self, request: object, client_address: object) -> None:
                if not isinstance(sys.exc_info()[1], OSError):
                    super().handle_error(request, client_address)

        self.channel = channel
        self._server: Any = QuietServer(LOOPBACK_HOST, port, interface="virtual", channel=channel)
        self.port: int = self._server.server_port
        self._thread = threading.Thread(
            target=self._server.serve_forever, name=f"can-bus-server-{self.port}", daemon=True
        )
        self._thread.start()

    @property
    def url(self) -> str:
        return channel_url(self.port)

    def close(self) -> None:
        """Stop accepting clients and close the listening socket (a connected client's
        handler is a daemon thread: it ends with this process)."""
        self._server.shutdown()
        self._server.server_close()
        self._thread.join(SERVER_STOP_TIMEOUT_S)

    def __enter__(self) -> LoopbackBusServer:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()
