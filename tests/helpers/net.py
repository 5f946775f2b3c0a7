"""Loopback sockets, a real uvicorn server on one, and requests sent over a socket by hand."""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager

import uvicorn

from service import codec
from service.app import create_app
from service.settings import Settings

HOST = "127.0.0.1"  # every server a test starts listens on loopback only


def free_socket() -> socket.socket:
    """A socket bound to a free loopback port and not listening; handing it to a server leaves no race for the port."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind((HOST, 0))
    return sock


def free_port() -> int:
    """A loopback TCP port nobody listens on now, for a server that must bind it itself (a subprocess, gRPC)."""
    with free_socket() as sock:
        return sock.getsockname()[1]


@contextmanager
def serve(settings: Settings, timeout_s: float = 60.0) -> Iterator[str]:
    """A real uvicorn server for `settings` on a free loopback port; yields its base URL."""
    sock = free_socket()
    server = uvicorn.Server(uvicorn.Config(create_app(settings), log_level="warning", lifespan="on"))
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    thread.start()
    deadline = time.monotonic() + timeout_s
    while not server.started and thread.is_alive() and time.monotonic() < deadline:
        time.sleep(0.02)
    try:
        if not server.started:
            raise RuntimeError("uvicorn did not start")
        yield f"http://{HOST}:{sock.getsockname()[1]}"
    finally:
        server.should_exit = True
        thread.join(timeout=15)
        sock.close()


class Upload:
    """One POST over its own connection, sent by hand in as many pieces as the test likes."""

    def __init__(self, port: int, body: bytes, path: str = "/v1/models/wote/predict") -> None:
        self.sock = socket.create_connection((HOST, port), timeout=30)
        self.head = (
            f"POST {path} HTTP/1.1\r\nHost: test\r\nContent-Type: {codec.MSGPACK}\r\n"
            f"Content-Length: {len(body)}\r\n\r\n"
        ).encode()
        self.data, self.sent = self.head + body, 0

    def send(self, upto: int | None = None) -> None:
        """Send the request up to byte `upto` (all of it by default)."""
        upto = len(self.data) if upto is None else upto
        self.sock.sendall(self.data[self.sent : upto])
        self.sent = upto

    def response(self) -> tuple[int, dict[str, str], bytes]:
        """Status, headers and body of the answer (Content-Length framed), then the connection is closed."""
        raw = b""
        while b"\r\n\r\n" not in raw:
            chunk = self.sock.recv(65536)
            assert chunk, f"connection closed without an answer after {raw!r}"
            raw += chunk
        head, _, body = raw.partition(b"\r\n\r\n")
        lines = head.decode("latin-1").split("\r\n")
        headers = {k.lower(): v.strip() for k, _, v in (line.partition(":") for line in lines[1:])}
        while len(body) < int(headers["content-length"]):
            chunk = self.sock.recv(65536)
            assert chunk, "connection closed in the middle of the answer"
            body += chunk
        self.sock.close()
        return int(lines[0].split()[1]), headers, body
