"""A TCP relay on a free loopback port, the base of the tests' proxies: it accepts, counts and
hands each connection to `_serve` on a thread of its own."""

from __future__ import annotations

import socket
import threading

from conedata.storage.loopback import free_port


class TcpRelay:
    """Accepts connections for `upstream` ("http://host:port"); subclasses say what to do."""

    def __init__(self, upstream: str) -> None:
        host, port = upstream.removeprefix("http://").split(":")
        self.upstream = (host, int(port))
        self.port = free_port()
        self.connections = 0
        self.lock = threading.Lock()
        self.server = socket.create_server(("127.0.0.1", self.port))
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self) -> None:
        while True:
            try:
                client, _ = self.server.accept()
            except OSError:
                return
            self.connections += 1
            threading.Thread(target=self._serve, args=(client,), daemon=True).start()

    def _serve(self, client: socket.socket) -> None:
        raise NotImplementedError

    def stop(self) -> None:
        self.server.close()
