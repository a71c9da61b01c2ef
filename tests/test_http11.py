"""The signed S3 client's HTTP/1.1 connection, against canned answers from a real socket."""

from __future__ import annotations

import http.client
import socket
import threading
from collections.abc import Iterator
from contextlib import contextmanager

import pytest

from conedata.http11 import Connection


@contextmanager
def canned(*answers: bytes) -> Iterator[tuple[int, list[bytes]]]:
    """A loopback server that answers the requests of one connection with `answers` in turn
    (then closes it); yields its port and the requests it received."""
    listener = socket.create_server(("127.0.0.1", 0))
    got: list[bytes] = []

    def serve() -> None:
        conn, _ = listener.accept()
        with conn:
            buf = b""
            for answer in answers:
                while b"\r\n\r\n" not in buf:
                    data = conn.recv(65536)
                    if not data:
                        return
                    buf += data
                head, _, buf = buf.partition(b"\r\n\r\n")
                length = next((int(line.split(b":")[1]) for line in head.split(b"\r\n")
                               if line.lower().startswith(b"content-length:")), 0)
                while len(buf) < length:
                    buf += conn.recv(65536)
                got.append(head + b"\r\n\r\n" + buf[:length])
                buf = buf[length:]
                conn.sendall(answer)

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    try:
        yield listener.getsockname()[1], got
    finally:
        listener.close()
        thread.join(5)


def ok(body: bytes, *extra: str) -> bytes:
    head = ["HTTP/1.1 200 OK", f"Content-Length: {len(body)}", *extra]
    return ("\r\n".join(head) + "\r\n\r\n").encode() + body


def test_keep_alive_requests_and_bodies() -> None:
    big = bytes(range(256)) * 2000  # larger than one recv
    with canned(ok(b"first", 'ETag: "e1"'), ok(big), ok(b"")) as (port, got):
        conn = Connection("127.0.0.1", port)
        first = conn.request("GET", "/b/k", {"X-Amz-Date": "d"})
        assert (first.status, first.body, first.headers["etag"]) == (200, b"first", '"e1"')
        assert not first.will_close
        put = conn.request("PUT", "/b/k2", {}, big)
        assert put.body == big
        empty = conn.request("PUT", "/b/k3", {})
        assert empty.body == b""
        conn.close()
    assert got[0].startswith(b"GET /b/k HTTP/1.1\r\n")
    assert f"Host: 127.0.0.1:{port}\r\n".encode() in got[0] and b"X-Amz-Date: d\r\n" in got[0]
    assert b"Content-Length" not in got[0]  # no body, no length on a GET
    assert got[1].endswith(big) and f"Content-Length: {len(big)}".encode() in got[1]
    assert b"Content-Length: 0\r\n" in got[2]  # an empty PUT still says so


def test_chunked_interim_and_repeated_headers() -> None:
    chunked = (b"HTTP/1.1 100 Continue\r\n\r\n"
               b"HTTP/1.1 200 OK\r\nTransfer-Encoding: chunked\r\nX-A: 1\r\nx-a: 2\r\n\r\n"
               b"5;ext=1\r\nhello\r\n1\r\n \r\n5\r\nworld\r\n0\r\nTrailer: t\r\n\r\n")
    with canned(chunked, ok(b"after")) as (port, _):
        conn = Connection("127.0.0.1", port)
        resp = conn.request("GET", "/list?x=1", {})
        assert (resp.status, resp.body, resp.headers["x-a"]) == (200, b"hello world", "1, 2")
        assert conn.request("GET", "/next", {}).body == b"after"  # nothing left over


def test_head_204_and_read_to_close() -> None:
    answers = (b"HTTP/1.1 200 OK\r\nContent-Length: 99\r\n\r\n",  # HEAD: the length, no body
               b"HTTP/1.1 204 No Content\r\n\r\n",
               b"HTTP/1.1 404 Not Found\r\nConnection: close\r\n\r\n<Error>no</Error>")
    with canned(*answers) as (port, _):
        conn = Connection("127.0.0.1", port)
        assert conn.request("HEAD", "/k", {}).body == b""
        assert conn.request("DELETE", "/k", {}).status == 204
        gone = conn.request("GET", "/k", {})
        assert (gone.status, gone.body, gone.will_close) == (404, b"<Error>no</Error>", True)


def test_http10_answer_closes() -> None:
    with canned(b"HTTP/1.0 200 OK\r\nContent-Length: 2\r\n\r\nok") as (port, _):
        assert Connection("127.0.0.1", port).request("GET", "/", {}).will_close


@pytest.mark.parametrize("answer, error", [
    (b"SSH-2.0-OpenSSH\r\n\r\n", http.client.BadStatusLine),
    (b"HTTP/1.1 OK\r\n\r\n", http.client.BadStatusLine),
    (b"HTTP/1.1 200 OK\r\nno colon here\r\n\r\n", http.client.HTTPException),
    (b"HTTP/1.1 200 OK\r\nContent-Length: ten\r\n\r\n", http.client.HTTPException),
    (b"HTTP/1.1 200 OK\r\nContent-Length: 10\r\n\r\nshort", http.client.IncompleteRead),
    (b"HTTP/1.1 200 OK\r\nTransfer-Encoding: chunked\r\n\r\nzz\r\n", http.client.HTTPException),
    (b"HTTP/1.1 200 OK\r\nTransfer-Encoding: chunked\r\n\r\n3\r\nabcXY", http.client.HTTPException),
    (b"HTTP/1.1 200 OK\r\nContent-Len", http.client.RemoteDisconnected),
    (b"", http.client.RemoteDisconnected),
    (b"HTTP/1.1 200 OK\r\n" + b"X: " + b"y" * 70_000, http.client.LineTooLong),
])
def test_broken_answers_are_http_errors(answer: bytes, error: type[Exception]) -> None:
    with canned(answer) as (port, _), pytest.raises(error):
        Connection("127.0.0.1", port, read_timeout=5).request("GET", "/", {})


def test_dead_server_is_an_os_error() -> None:
    with socket.create_server(("127.0.0.1", 0)) as s:
        port = s.getsockname()[1]
    with pytest.raises(OSError):
        Connection("127.0.0.1", port, connect_timeout=1)


def test_silent_server_times_out() -> None:
    with socket.create_server(("127.0.0.1", 0)) as s:
        conn = Connection("127.0.0.1", s.getsockname()[1], read_timeout=0.3)
        with pytest.raises(TimeoutError):
            conn.request("GET", "/", {})


def test_host_header_is_what_botocore_signs() -> None:
    """The port only when it is not the scheme's default; IPv6 addresses in brackets."""
    with canned(ok(b"")) as (port, got):
        conn = Connection("127.0.0.1", port)
        conn.request("GET", "/", {})
        conn.close()
    assert f"Host: 127.0.0.1:{port}\r\n".encode() in got[0]
    with socket.create_server(("::1", 0), family=socket.AF_INET6) as s:
        port = s.getsockname()[1]
        assert Connection("::1", port).host == f"[::1]:{port}"
