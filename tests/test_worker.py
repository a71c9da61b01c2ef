"""app.worker's request reading, and the gunicorn internals it relies on (a gunicorn upgrade
that changes one of them fails here, not in production)."""

from __future__ import annotations

import inspect
import socket

import pytest
from gunicorn.config import Config
from gunicorn.workers import gthread

from app import MAX_BODY
from app.serve import gunicorn_options
from app.worker import MAX_HEAD, Worker, complete

HEAD = b"PUT /api/x HTTP/1.1\r\nHost: x\r\nContent-Length: 5\r\n\r\n"


@pytest.mark.parametrize("data, done", [
    (b"", False), (b"GET / HTTP/1.1\r\nHost: x\r\n", False), (b"GET / HTTP/1.1\r\n\r\n", True),
    (HEAD, False), (HEAD + b"abcd", False), (HEAD + b"abcde", True),
    (HEAD.replace(b"Content-Length", b"content-LENGTH") + b"abcde", True),
    (b"PUT / HTTP/1.1\r\nContent-Length: %d\r\n\r\n" % (MAX_BODY + 1), True),  # refused unread
    (b"PUT / HTTP/1.1\r\nTransfer-Encoding: chunked\r\n\r\n5\r\n", True),
    (b"GET /" + b"a" * MAX_HEAD, True),  # the parser refuses it
])
def test_a_request_is_complete_with_its_head_and_body(data: bytes, done: bool) -> None:
    assert complete(data) is done


def test_gthread_still_has_what_the_worker_uses() -> None:
    assert isinstance(gthread._DEFER, object)
    # A deferred connection waits in the poller (not in a thread) until it is readable.
    finish = inspect.getsource(gthread.ThreadWorker.finish_request)
    assert "result is _DEFER" in finish and "pending_conns" in finish
    handle = inspect.getsource(gthread.ThreadWorker.handle)
    assert "conn.data_ready" in handle and "conn.init()" in handle
    assert "next(conn.parser)" in handle
    for name in ("handle", "handle_request", "set_accept_enabled", "wait_for_and_dispatch_events",
                 "init_process"):
        assert getattr(Worker, name) is not getattr(gthread.ThreadWorker, name)
        assert callable(getattr(gthread.ThreadWorker, name))
    assert hasattr(gthread.ThreadWorker, "nr_conns") or "self.nr_conns" in inspect.getsource(
        gthread.ThreadWorker.__init__)


def test_a_request_put_back_in_the_parser_is_read_without_the_socket() -> None:
    ours, theirs = socket.socketpair()
    try:
        conn = gthread.TConn(Config(), ours, ("127.0.0.1", 1), ("127.0.0.1", 2))
        assert conn.parser is None and conn.data_ready is False and not conn.initialized
        conn.init()
        ours.settimeout(0.5)  # a read from the socket would time out: nothing was sent on it
        assert conn.parser.unreader.take_buffered() == b""
        conn.parser.unreader.unread(HEAD + b"abcde")
        req = next(conn.parser)
        assert (req.method, req.path, req.body.read()) == ("PUT", "/api/x", b"abcde")
    finally:
        ours.close()
        theirs.close()


def test_every_serve_option_is_a_gunicorn_setting() -> None:
    options = gunicorn_options(host="127.0.0.1", port=1, workers=2, threads=2, access_log=False)
    assert set(options) <= set(Config().settings), set(options) - set(Config().settings)
    assert options["worker_class"] is Worker and options["control_socket_disable"] is True
