"""A loopback TCP relay in front of a real redis-server that can lose one transaction's reply.

Armed, it forwards the next EXEC to the server (which applies the transaction) and then closes the
client's connection instead of relaying the reply: what a client sees when the server or the network
dies between committing and answering. Every other byte, and every later connection, passes through.
"""

from __future__ import annotations

import socket
import threading

_EXEC = b"\r\nEXEC\r\n"  # the RESP encoding of EXEC ends "$4\r\nEXEC\r\n"


class LostReplyRelay:
    def __init__(self, upstream_port: int, reply_timeout_s: float = 10.0):
        self.upstream_port = upstream_port
        self.reply_timeout_s = reply_timeout_s
        self._listener = socket.create_server(("127.0.0.1", 0))
        self.port = self._listener.getsockname()[1]
        self._armed = threading.Event()
        self.replies_dropped = 0
        self._sockets: list[socket.socket] = []
        threading.Thread(target=self._accept, daemon=True).start()

    def url(self, password: str) -> str:
        return f"redis://:{password}@127.0.0.1:{self.port}/0"

    def arm(self) -> None:
        """Lose the reply to the next EXEC that passes through."""
        self._armed.set()

    def _accept(self) -> None:
        while True:
            try:
                client, _ = self._listener.accept()
            except OSError:
                return
            server = socket.create_connection(("127.0.0.1", self.upstream_port))
            self._sockets += [client, server]
            holding = threading.Event()  # set once this connection's EXEC went out: relay no reply after it
            answered = threading.Event()  # set once the server began its EXEC reply: the transaction is applied
            threading.Thread(target=self._client_to_server, args=(client, server, holding, answered),
                             daemon=True).start()
            threading.Thread(target=self._server_to_client, args=(server, client, holding, answered),
                             daemon=True).start()

    def _client_to_server(self, client: socket.socket, server: socket.socket, holding: threading.Event,
                          answered: threading.Event) -> None:
        tail = b""
        while data := _recv(client):
            # an EXEC that ends in this data (it may start in the tail of the last)
            if self._armed.is_set() and (tail + data).find(_EXEC, max(0, len(tail) - len(_EXEC) + 1)) >= 0:
                self._armed.clear()
                holding.set()  # before the server can see EXEC, so its reply is never relayed
                server.sendall(data)
                self.replies_dropped += answered.wait(self.reply_timeout_s)
                _close(client, server)
                return
            server.sendall(data)
            tail = data[-len(_EXEC):]
        _close(client, server)

    @staticmethod
    def _server_to_client(server: socket.socket, client: socket.socket, holding: threading.Event,
                          answered: threading.Event) -> None:
        held = b""
        while data := _recv(server):
            if not holding.is_set():
                client.sendall(data)
                continue
            held += data  # +OK and +QUEUED lines, then EXEC's reply: an array, the first line to start "*"
            if held.startswith(b"*") or b"\r\n*" in held:
                answered.set()
                return
        if not holding.is_set():
            _close(client, server)

    def close(self) -> None:
        _close(self._listener, *self._sockets)


def _recv(sock: socket.socket) -> bytes:
    try:
        return sock.recv(1 << 16)
    except OSError:
        return b""


def _close(*socks: socket.socket) -> None:
    for sock in socks:
        try:
            sock.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass
        sock.close()
