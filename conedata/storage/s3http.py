"""The S3 store's requests: signed by botocore's SigV4 signer, sent over the standard library's
http.client, one keep-alive connection per thread.

What boto3 would use comes from the boto3 client's configuration and the environment, resolved
as botocore resolves it: region, endpoint, addressing style, timeouts, `total_max_attempts`, the
CA bundle (`AWS_CA_BUNDLE` or the profile's `ca_bundle`, `REQUESTS_CA_BUNDLE`, else certifi's),
a client certificate, and proxies (`Config.proxies`, else `HTTP(S)_PROXY` and `NO_PROXY`).
Credentials come from botocore's resolver once and are frozen per request, so refreshable ones
(a role, SSO, a credential process) renew themselves. urllib3's pool was measured against
http.client here and spends clearly more client CPU per request (bench/ab_s3_store.py); the
store's requests need none of what it adds beyond keep-alive.
"""

from __future__ import annotations

import http.client
import os
import random
import re
import ssl
import threading
import time
from typing import Any
from urllib.parse import quote, urlsplit

from conedata.storage.protocol import StoreError, StoreUnavailable

_RETRY_STATUS = (500, 502, 503, 504)
_DNS_BUCKET = re.compile(r"^[a-z0-9][a-z0-9-]{1,61}[a-z0-9]$")


class BodyTooLarge(Exception):
    """A 2xx answer's body is over the limit the request set (the rest left unread)."""

    def __init__(self, size: int) -> None:
        super().__init__(f"body of {size} bytes")
        self.size = size


class Transport:
    """Signed requests to one bucket of `store` (an S3Store: its client, bucket and URL)."""

    def __init__(self, store: Any) -> None:
        import botocore.session
        from botocore.httpsession import ProxyConfiguration, get_cert_path
        from botocore.utils import get_environ_proxies

        self.where = f"S3 at {store.endpoint} for {store.url}"
        session = botocore.session.get_session()
        credentials = self._credentials(session.get_credentials)
        if credentials is None:
            raise StoreError(f"no AWS credentials for {store.url} at {store.endpoint}")
        self.credentials = credentials
        meta = store.client.meta
        config = meta.config
        self.region = meta.region_name or "us-east-1"
        endpoint = urlsplit(store.endpoint)
        self.tls = endpoint.scheme == "https"
        host = endpoint.hostname or ""
        style = (config.s3 or {}).get("addressing_style") or "auto"
        virtual = style == "virtual" or (style == "auto" and host.endswith(".amazonaws.com")
                                         and bool(_DNS_BUCKET.match(store.bucket)))
        self.host = f"{store.bucket}.{host}" if virtual else host
        self.port = endpoint.port or (443 if self.tls else 80)
        netloc = self.host if endpoint.port is None else f"{self.host}:{endpoint.port}"
        self.origin = f"{endpoint.scheme}://{netloc}"
        prefix = endpoint.path.rstrip("/")
        self.base = f"{prefix}/" if virtual else f"{prefix}/{quote(store.bucket)}/"
        self.timeouts = (config.connect_timeout, config.read_timeout)
        self.attempts = max(1, int((config.retries or {}).get("total_max_attempts", 4)))
        verify = session.get_config_variable("ca_bundle") or os.environ.get("REQUESTS_CA_BUNDLE", True)
        self.context: ssl.SSLContext | None = None
        if self.tls:
            if verify:
                self.context = ssl.create_default_context(cafile=get_cert_path(verify))
            else:
                self.context = ssl._create_unverified_context()
            cert = config.client_cert
            if cert:
                self.context.load_cert_chain(*(cert if isinstance(cert, tuple) else (cert,)))
        proxies = ProxyConfiguration(proxies=config.proxies or get_environ_proxies(self.origin))
        self.proxy = proxies.proxy_url_for(self.origin)
        self.proxy_headers: dict[str, str] = {}
        if self.proxy:
            if urlsplit(self.proxy).scheme != "http":
                raise StoreError(f"proxy {self.proxy} for {store.url}: only http:// proxies "
                                 "are supported")
            self.proxy_headers = proxies.proxy_headers_for(self.proxy)
        self._local = threading.local()

    def _credentials(self, get: Any) -> Any:
        """`get()`, with a failing credential source (a profile, a process, SSO) a store error."""
        from botocore.exceptions import BotoCoreError

        try:
            return get()
        except BotoCoreError as e:
            raise StoreError(f"cannot get AWS credentials for {self.where}: {e}") from e

    def _connection(self) -> http.client.HTTPConnection:
        conn: http.client.HTTPConnection | None = getattr(self._local, "conn", None)
        if conn is None:
            connect, read = self.timeouts
            host, port = self.host, self.port
            if self.proxy:
                proxy = urlsplit(self.proxy)
                host, port = proxy.hostname or "", proxy.port or 80
            if self.context is not None:
                conn = http.client.HTTPSConnection(host, port, timeout=connect,
                                                   context=self.context)
                if self.proxy:  # TLS to the endpoint inside a CONNECT tunnel
                    conn.set_tunnel(self.host, self.port, headers=self.proxy_headers)
            else:
                conn = http.client.HTTPConnection(host, port, timeout=connect)
            conn.connect()
            assert conn.sock is not None
            conn.sock.settimeout(read)
            self._local.conn = conn
        return conn

    def _drop(self) -> None:
        conn = getattr(self._local, "conn", None)
        if conn is not None:
            conn.close()
        self._local.conn = None

    def send(self, method: str, key: str | None, headers: dict[str, str], body: bytes,
             query: str, *, limit: int | None) -> tuple[int, http.client.HTTPMessage, bytes]:
        """(status, headers, body) of one signed request on the full `key` (the bucket for
        None, with a `query` already encoded as SigV4 wants it), retried on connection errors
        and 5xx answers; BodyTooLarge if a 2xx answer's body is over `limit` bytes."""
        from botocore.auth import S3SigV4Auth
        from botocore.awsrequest import AWSRequest

        target = self.base + quote(key, safe="/~") if key is not None else self.base[:-1] or "/"
        if query:
            target += "?" + query
        url = self.origin + target
        for attempt in range(self.attempts):
            request = AWSRequest(method=method, url=url, data=body, headers=headers)
            # Frozen per request: refreshable credentials renew themselves near expiry.
            frozen = self._credentials(self.credentials.get_frozen_credentials)
            S3SigV4Auth(frozen, "s3", self.region).add_auth(request)
            signed = dict(request.headers.items())
            if self.proxy and not self.tls:  # a plain-HTTP proxy forwards the whole URL
                signed.update(self.proxy_headers)
            last = attempt == self.attempts - 1
            try:
                conn = self._connection()
                conn.request(method, url if self.proxy and not self.tls else target,
                             body=body if body or method in ("PUT", "POST") else None,
                             headers=signed)
                answer = conn.getresponse()
                data = self._read(answer, limit)
            except ssl.SSLCertVerificationError as e:
                self._drop()
                raise StoreError(f"TLS to {self.where} failed: {e} (AWS_CA_BUNDLE names a CA "
                                 "to trust)") from e
            except (OSError, http.client.HTTPException) as e:
                # A keep-alive connection the server closed, a dead server, a timeout.
                self._drop()
                if last:
                    raise StoreUnavailable(f"cannot reach {self.where}: {e}") from e
                time.sleep(_backoff(attempt))
                continue
            if answer.will_close:
                self._drop()
            if answer.status in _RETRY_STATUS and not last:
                time.sleep(_backoff(attempt + 1))
                continue
            return answer.status, answer.headers, data
        raise AssertionError("unreachable")

    def _read(self, answer: http.client.HTTPResponse, limit: int | None) -> bytes:
        """The whole body; over `limit` (2xx only), BodyTooLarge with the connection dropped
        and the rest unread."""
        if limit is None or not 200 <= answer.status < 300:
            return answer.read()
        length = answer.getheader("content-length")
        if length is not None and length.isdigit() and int(length) > limit:
            self._drop()
            raise BodyTooLarge(int(length))
        data = answer.read(limit + 1)
        if len(data) > limit:  # no Content-Length: known only once read this far
            self._drop()
            raise BodyTooLarge(len(data))
        return data + answer.read()


def _backoff(attempt: int) -> float:
    """Seconds before retry `attempt` (0: at once, as a stale keep-alive connection needs)."""
    return min(5.0, 0.2 * attempt * (1 + random.random()))
