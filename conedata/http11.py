"""One keep-alive HTTP/1.1 client connection, for the signed S3 requests of `conedata.storage`.

http.client spends most of a small S3 request's client CPU beyond the socket's own (a buffered
file object per response, headers through the email parser); this client does not
(bench/ab_s3_store.py compares them). This speaks just what
those requests need: a request with a body of known length, and answers with
Content-Length, chunked or read-to-close bodies, HEAD and 1xx/204/304 without one.
"""

from __future__ import annotations

import http.client
import socket
import ssl
from typing import NamedTuple

MAX_HEAD = 64 * 1024  # status line and headers of one answer
_NO_BODY = (204, 304)


class Response(NamedTuple):
    status: int
    headers: dict[str, str]  # names lowercased; repeated headers joined with ", "
    body: bytes
    will_close: bool  # the server closes the connection after this answer


class BodyTooLarge(Exception):
    """A successful answer's body is over the limit the request set (not read if its
    Content-Length said so; a chunked or read-to-close one is only known once read)."""

    def __init__(self, size: int) -> None:
        super().__init__(f"body of {size} bytes")
        self.size = size


class Connection:
    """A connection to host:port; `request` sends one request and reads its whole answer.
    Socket errors are OSError, a malformed or cut-off answer an http.client.HTTPException."""

    def __init__(self, host: str, port: int | None, *, tls: bool = False,
                 connect_timeout: float = 3, read_timeout: float = 30) -> None:
        default = 443 if tls else 80
        sock = socket.create_connection((host, port or default), timeout=connect_timeout)
        try:
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            if tls:
                sock = ssl.create_default_context().wrap_socket(sock, server_hostname=host)
            sock.settimeout(read_timeout)
        except BaseException:
            sock.close()
            raise
        self.sock = sock
        name = f"[{host}]" if ":" in host else host  # an IPv6 address
        # As botocore signs it (and http.client sends it): the port only when not the default.
        self.host = name if port in (None, default) else f"{name}:{port}"
        self._buf = bytearray()

    def close(self) -> None:
        self.sock.close()

    def request(self, method: str, target: str, headers: dict[str, str],
                body: bytes = b"", *, limit: int | None = None) -> Response:
        """Send and read the answer; BodyTooLarge if a 2xx answer's body has more than `limit`
        bytes (unread where Content-Length tells, so the connection is of no further use)."""
        lines = [f"{method} {target} HTTP/1.1", f"Host: {self.host}", "Accept-Encoding: identity"]
        lines += [f"{k}: {v}" for k, v in headers.items()]
        if body or method in ("PUT", "POST"):
            lines.append(f"Content-Length: {len(body)}")
        self.sock.sendall(("\r\n".join(lines) + "\r\n\r\n").encode("latin-1") + body)
        while True:
            version, status, found = self._head()
            if not 100 <= status < 200:  # skip 100 Continue and other interim answers
                break
        tokens = {t.strip().lower() for t in found.get("connection", "").split(",")}
        close = "close" in tokens or (version == "HTTP/1.0" and "keep-alive" not in tokens)
        if method == "HEAD" or status in _NO_BODY:
            data = b""
        elif "chunked" in found.get("transfer-encoding", "").lower():
            data = self._chunked()
        elif "content-length" in found:
            try:
                length = int(found["content-length"])
            except ValueError:
                raise http.client.HTTPException(
                    f"bad Content-Length {found['content-length']!r}") from None
            if limit is not None and length > limit and 200 <= status < 300:
                raise BodyTooLarge(length)
            data = self._exact(length)
        else:
            data, close = self._to_close(), True
        if limit is not None and len(data) > limit and 200 <= status < 300:
            raise BodyTooLarge(len(data))
        return Response(status, found, data, close)

    def _fill(self) -> None:
        data = self.sock.recv(65536)
        if not data:
            raise http.client.RemoteDisconnected("the server closed the connection mid-answer")
        self._buf += data

    def _line(self) -> bytes:
        while (end := self._buf.find(b"\r\n")) < 0:
            if len(self._buf) > MAX_HEAD:
                raise http.client.LineTooLong("chunk size line")
            self._fill()
        line = bytes(self._buf[:end])
        del self._buf[:end + 2]
        return line

    def _head(self) -> tuple[str, int, dict[str, str]]:
        while (end := self._buf.find(b"\r\n\r\n")) < 0:
            if len(self._buf) > MAX_HEAD:
                raise http.client.LineTooLong("answer headers")
            self._fill()
        status_line, *lines = bytes(self._buf[:end]).decode("latin-1").split("\r\n")
        del self._buf[:end + 4]
        parts = status_line.split(" ", 2)
        if len(parts) < 2 or not parts[0].startswith("HTTP/") or not parts[1].isdigit():
            raise http.client.BadStatusLine(status_line)
        headers: dict[str, str] = {}
        for line in lines:
            name, sep, value = line.partition(":")
            if not sep:
                raise http.client.HTTPException(f"malformed header line {line!r}")
            key, value = name.strip().lower(), value.strip()
            headers[key] = f"{headers[key]}, {value}" if key in headers else value
        return parts[0], int(parts[1]), headers

    def _exact(self, n: int) -> bytes:
        if len(self._buf) >= n:
            out = bytes(self._buf[:n])
            del self._buf[:n]
            return out
        body = bytearray(n)  # the rest straight into place: no growing buffer for a large body
        view, have = memoryview(body), len(self._buf)
        view[:have] = self._buf
        self._buf.clear()
        while have < n:
            got = self.sock.recv_into(view[have:])
            if not got:
                raise http.client.IncompleteRead(bytes(body[:have]), n - have)
            have += got
        return bytes(body)

    def _chunked(self) -> bytes:
        parts: list[bytes] = []
        while True:
            size_text = self._line().split(b";", 1)[0].strip()
            try:
                size = int(size_text, 16)
            except ValueError:
                raise http.client.HTTPException(f"bad chunk size {size_text!r}") from None
            if size == 0:
                while self._line():  # trailers, up to the empty line
                    pass
                return b"".join(parts)
            parts.append(self._exact(size))
            if self._exact(2) != b"\r\n":
                raise http.client.HTTPException("chunk not followed by CRLF")

    def _to_close(self) -> bytes:
        parts = [bytes(self._buf)]
        self._buf.clear()
        while data := self.sock.recv(65536):
            parts.append(data)
        return b"".join(parts)
