"""A conditional write whose answer is lost is retried by boto3; the retry meets the object its
first attempt stored and must call that a success, never a conflict (issue 16 items 10, 11).

The answer is lost for real: a TCP proxy on loopback forwards the PUT to the S3 server and then
closes the client's connection instead of passing the server's answer on.
"""

from __future__ import annotations

import contextlib
import socket
import threading
import uuid
from collections.abc import Iterator

import pytest

from conedata.storage import PreconditionFailed, S3Store, s3_client
from relay import TcpRelay


class DroppingProxy(TcpRelay):
    """Forwards every connection to `upstream`; drops the answer to the next PUT when armed."""

    def __init__(self, upstream: str) -> None:
        super().__init__(upstream)
        self.armed = 0  # answers to PUTs still to drop
        self.dropped = 0

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def _serve(self, client: socket.socket) -> None:
        upstream = socket.create_connection(self.upstream)
        state = {"method": b""}
        threading.Thread(target=self._down, args=(upstream, client, state), daemon=True).start()
        self._up(client, upstream, state)

    def _up(self, client: socket.socket, upstream: socket.socket, state: dict[str, bytes]) -> None:
        with contextlib.suppress(OSError):
            while data := client.recv(65536):
                if data[:4] in (b"PUT ", b"GET ", b"HEAD", b"POST", b"DELE"):
                    state["method"] = data[:4]
                upstream.sendall(data)
        self._close(client, upstream)

    def _down(self, upstream: socket.socket, client: socket.socket, state: dict[str, bytes]) -> None:
        with contextlib.suppress(OSError):
            while data := upstream.recv(65536):
                with self.lock:
                    # "100 Continue" asks for the body: the write is not stored before it.
                    drop = (self.armed > 0 and state["method"] == b"PUT "
                            and not data.startswith(b"HTTP/1.1 100"))
                    if drop:
                        self.armed -= 1
                        self.dropped += 1
                if drop:  # the write is stored; its answer never reaches the client
                    break
                client.sendall(data)
        self._close(client, upstream)

    @staticmethod
    def _close(*socks: socket.socket) -> None:
        for s in socks:
            with contextlib.suppress(OSError):
                s.shutdown(socket.SHUT_RDWR)
            s.close()


@pytest.fixture(params=["moto", pytest.param("seaweed", marks=pytest.mark.s3real)])
def proxied(request: pytest.FixtureRequest) -> Iterator[tuple[S3Store, S3Store, DroppingProxy]]:
    """(store through the proxy, the same store direct, the proxy) on a fresh bucket."""
    endpoint = request.getfixturevalue(f"{request.param}_endpoint")
    bucket = f"retry-{uuid.uuid4().hex[:12]}"
    s3_client(endpoint).create_bucket(Bucket=bucket)
    proxy = DroppingProxy(endpoint)
    try:
        yield (S3Store(s3_client(proxy.url), bucket, "ds"), S3Store(s3_client(endpoint), bucket, "ds"),
               proxy)
    finally:
        proxy.stop()


def test_a_create_whose_answer_was_lost_is_a_success(proxied) -> None:
    store, direct, proxy = proxied
    proxy.armed = 1
    etag = store.put("claims/a.jpg.json", b"mine", if_none_match=True)
    assert proxy.dropped == 1  # the first answer really was lost, and the write retried
    assert direct.get("claims/a.jpg.json") == (b"mine", etag)


def test_an_update_whose_answer_was_lost_is_a_success(proxied) -> None:
    store, direct, proxy = proxied
    first = store.put("annotations/a.jpg.json", b'{"revision": 1}', if_none_match=True)
    proxy.armed = 1
    second = store.put("annotations/a.jpg.json", b'{"revision": 2}', if_match=first)
    assert proxy.dropped == 1
    assert direct.get("annotations/a.jpg.json") == (b'{"revision": 2}', second) and second != first


class CutShort(DroppingProxy):
    """Passes a PUT's headers on, then closes the connection before its body."""

    def _up(self, client: socket.socket, upstream: socket.socket, state: dict[str, bytes]) -> None:
        with contextlib.suppress(OSError):
            while data := client.recv(65536):
                with self.lock:
                    cut = self.armed > 0 and data.startswith(b"PUT ")
                    if cut:
                        self.armed -= 1
                        self.dropped += 1
                if cut:
                    upstream.sendall(data[:data.index(b"\r\n\r\n") + 4])
                    break
                upstream.sendall(data)
        self._close(client, upstream)


def test_a_write_cut_short_is_written_whole(seaweed_endpoint: str) -> None:
    """SeaweedFS stores a PUT whose connection drops after its headers as an empty object: the
    retry finds that object with its own token, and writes the bytes over it."""
    bucket = f"retry-{uuid.uuid4().hex[:12]}"
    s3_client(seaweed_endpoint).create_bucket(Bucket=bucket)
    proxy = CutShort(seaweed_endpoint)
    try:
        store = S3Store(s3_client(proxy.url), bucket, "ds")
        proxy.armed = 1
        etag = store.put("claims/c.jpg.json", b"whole claim", if_none_match=True)
        assert proxy.dropped == 1
        direct = S3Store(s3_client(seaweed_endpoint), bucket, "ds")
        assert direct.get("claims/c.jpg.json") == (b"whole claim", etag)
    finally:
        proxy.stop()


def test_someone_elses_write_is_still_a_conflict(proxied) -> None:
    """Even with the same bytes: only this write's own token makes a failed condition a success."""
    store, direct, proxy = proxied
    first = direct.put("annotations/b.jpg.json", b"v1", if_none_match=True)
    direct.put("annotations/b.jpg.json", b"v2", if_match=first)
    with pytest.raises(PreconditionFailed):
        store.put("annotations/b.jpg.json", b"v2", if_match=first)
    with pytest.raises(PreconditionFailed):
        store.put("annotations/b.jpg.json", b"v2", if_none_match=True)
    proxy.armed = 1  # a lost answer to a write that failed its condition is still that failure
    with pytest.raises(PreconditionFailed):
        store.put("annotations/b.jpg.json", b"v3", if_match=first)
    assert direct.get("annotations/b.jpg.json")[0] == b"v2"
