"""The S3 store's one HTTP path takes what boto3 would from its configuration and environment:
the CA bundle for TLS, the proxy, and credentials that are refreshed, frozen once per request.

Every server here is real, on loopback: moto's S3 server, reached through a relay that records
the bytes each request sends (and, for TLS, ends a TLS connection with a self-signed CA's
certificate in front of it).
"""

from __future__ import annotations

import contextlib
import datetime
import ipaddress
import json
import socket
import ssl
import sys
import threading
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest

from conedata.storage import NotFound, S3Store, StoreError, StoreUnavailable, s3_client
from relay import TcpRelay


class Relay(TcpRelay):
    """Forwards each connection to `upstream` (host, port), keeping every byte clients send;
    with `tls`, the relay's side of each connection is TLS."""

    def __init__(self, upstream: str, tls: ssl.SSLContext | None = None) -> None:
        super().__init__(upstream)
        self.tls = tls
        self.sent = bytearray()

    def url(self, scheme: str = "http") -> str:
        return f"{scheme}://127.0.0.1:{self.port}"

    def _serve(self, client: socket.socket) -> None:
        try:
            if self.tls is not None:
                client = self.tls.wrap_socket(client, server_side=True)
            upstream = socket.create_connection(self.upstream)
        except OSError:  # a client that refused our certificate
            client.close()
            return
        threading.Thread(target=self._pipe, args=(upstream, client, False), daemon=True).start()
        self._pipe(client, upstream, True)

    def _pipe(self, src: socket.socket, dst: socket.socket, record: bool) -> None:
        with contextlib.suppress(OSError):
            while data := src.recv(65536):
                if record:
                    with self.lock:
                        self.sent += data
                dst.sendall(data)
        for s in (src, dst):
            with contextlib.suppress(OSError):
                s.shutdown(socket.SHUT_RDWR)
            s.close()

    def take(self) -> bytes:
        with self.lock:
            out = bytes(self.sent)
            self.sent.clear()
        return out


@contextlib.contextmanager
def relay(upstream: str, tls: ssl.SSLContext | None = None) -> Iterator[Relay]:
    r = Relay(upstream, tls)
    try:
        yield r
    finally:
        r.stop()


@pytest.fixture
def bucket(moto_endpoint: str) -> str:
    name = f"cones-{uuid.uuid4().hex[:12]}"
    s3_client(moto_endpoint).create_bucket(Bucket=name)
    return name


def _self_signed(folder: Path) -> tuple[Path, ssl.SSLContext]:
    """A CA's certificate (the file to trust) and a server context with a certificate it
    signed for 127.0.0.1."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    now = datetime.datetime.now(datetime.UTC)

    def cert(subject: str, key: ec.EllipticCurvePrivateKey, issuer: str,
             signer: ec.EllipticCurvePrivateKey, ca: bool) -> x509.Certificate:
        builder = (x509.CertificateBuilder()
                   .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, subject)]))
                   .issuer_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, issuer)]))
                   .public_key(key.public_key()).serial_number(x509.random_serial_number())
                   .not_valid_before(now - datetime.timedelta(hours=1))
                   .not_valid_after(now + datetime.timedelta(days=1))
                   .add_extension(x509.BasicConstraints(ca=ca, path_length=None), critical=True))
        if not ca:
            builder = builder.add_extension(x509.SubjectAlternativeName(
                [x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]), critical=False)
        return builder.sign(signer, hashes.SHA256())

    ca_key, key = ec.generate_private_key(ec.SECP256R1()), ec.generate_private_key(ec.SECP256R1())
    ca_cert = cert("conedata test CA", ca_key, "conedata test CA", ca_key, True)
    server = cert("127.0.0.1", key, "conedata test CA", ca_key, False)
    pem = serialization.Encoding.PEM
    (folder / "ca.pem").write_bytes(ca_cert.public_bytes(pem))
    (folder / "server.pem").write_bytes(server.public_bytes(pem))
    (folder / "server.key").write_bytes(key.private_bytes(
        pem, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()))
    ctx = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
    ctx.load_cert_chain(folder / "server.pem", folder / "server.key")
    return folder / "ca.pem", ctx


def test_tls_trusts_the_ca_bundle_boto3_would(moto_endpoint: str, bucket: str, tmp_path: Path,
                                              monkeypatch: pytest.MonkeyPatch) -> None:
    ca, server = _self_signed(tmp_path)
    with relay(moto_endpoint, tls=server) as r:
        endpoint = r.url("https")
        monkeypatch.delenv("AWS_CA_BUNDLE", raising=False)
        monkeypatch.delenv("REQUESTS_CA_BUNDLE", raising=False)
        untrusted = S3Store(s3_client(endpoint), bucket, "ds")
        with pytest.raises(StoreError, match="TLS .*certificate verify failed") as failed:
            untrusted.read("a")
        assert not isinstance(failed.value, StoreUnavailable)  # refused, not worth a retry
        monkeypatch.setenv("AWS_CA_BUNDLE", str(ca))
        store = S3Store(s3_client(endpoint), bucket, "ds")
        store.put("cone_img/a.jpg", b"over TLS", if_none_match=True)
        assert store.read("cone_img/a.jpg") == b"over TLS"
        assert list(store.list("cone_img/")) == ["cone_img/a.jpg"]
        with pytest.raises(NotFound):
            store.read("cone_img/missing.jpg")
        assert b"PUT /" + bucket.encode() + b"/ds/cone_img/a.jpg" in r.take()  # through TLS


CREDENTIAL_PROCESS = """
import datetime, json, sys
key = open(sys.argv[1]).read().strip()
soon = datetime.datetime.now(datetime.UTC) + datetime.timedelta(minutes=5)
print(json.dumps({"Version": 1, "AccessKeyId": key, "SecretAccessKey": "secret-" + key,
                  "Expiration": soon.isoformat()}))
"""


def test_credentials_are_refreshed_and_frozen_per_request(moto_endpoint: str, bucket: str,
                                                         tmp_path: Path,
                                                         monkeypatch: pytest.MonkeyPatch) -> None:
    """Credentials that expire (a credential_process, as SSO or an assumed role would give) are
    taken from boto3's resolver and renewed as they near expiry: each request is signed with
    the keys current when it is sent, not those of the store's first request."""
    (tmp_path / "process.py").write_text(CREDENTIAL_PROCESS)
    key_file = tmp_path / "key"
    (tmp_path / "config").write_text(
        f"[profile rolling]\ncredential_process = {sys.executable} {tmp_path / 'process.py'} "
        f"{key_file}\n")
    for name in ("AWS_ACCESS_KEY_ID", "AWS_SECRET_ACCESS_KEY", "AWS_SESSION_TOKEN"):
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setenv("AWS_CONFIG_FILE", str(tmp_path / "config"))
    monkeypatch.setenv("AWS_SHARED_CREDENTIALS_FILE", str(tmp_path / "none"))
    monkeypatch.setenv("AWS_PROFILE", "rolling")
    monkeypatch.setattr("boto3.DEFAULT_SESSION", None)  # it holds the profiles it read first
    key_file.write_text("AKIDFIRST")
    with relay(moto_endpoint) as r:
        store = S3Store(s3_client(r.url()), bucket, "ds")
        store.put("annotations/a.json", b"{}")
        key_file.write_text("AKIDSECOND")
        assert store.read("annotations/a.json") == b"{}"
        sent = r.take()
    first, second = sent.split(b"GET /", 1)
    assert b"Credential=AKIDFIRST/" in first and b"AKIDSECOND" not in first
    assert b"Credential=AKIDSECOND/" in second and b"AKIDFIRST" not in second


@pytest.mark.parametrize("bypass", [False, True])
def test_http_proxy_from_the_environment(moto_endpoint: str, bucket: str, bypass: bool,
                                         monkeypatch: pytest.MonkeyPatch) -> None:
    """HTTP_PROXY is used as boto3 uses it (the whole URL in the request line), NO_PROXY too."""
    with relay(moto_endpoint) as proxy:
        monkeypatch.setenv("HTTP_PROXY", proxy.url())
        monkeypatch.setenv("NO_PROXY", "127.0.0.1" if bypass else "")
        store = S3Store(s3_client(moto_endpoint), bucket, "ds")
        store.put("cone_img/p.jpg", b"via proxy", if_none_match=True)
        assert store.read("cone_img/p.jpg") == b"via proxy"
        sent = proxy.take()
    if bypass:
        assert sent == b""
    else:
        assert f"PUT {moto_endpoint}/{bucket}/ds/cone_img/p.jpg HTTP/1.1".encode() in sent
        assert f"GET {moto_endpoint}/{bucket}/ds/cone_img/p.jpg HTTP/1.1".encode() in sent


class ConnectProxy(Relay):
    """An HTTP proxy that only tunnels: CONNECT host:port, then bytes both ways."""

    def __init__(self) -> None:
        super().__init__("http://127.0.0.1:9")
        self.tunnels: list[bytes] = []

    def _serve(self, client: socket.socket) -> None:
        head = b""
        while b"\r\n\r\n" not in head:
            got = client.recv(4096)
            if not got:
                client.close()
                return
            head += got
        line = head.split(b"\r\n", 1)[0]
        self.tunnels.append(line)
        host, port = line.split()[1].decode().rsplit(":", 1)
        upstream = socket.create_connection((host, int(port)))
        client.sendall(b"HTTP/1.1 200 Connection established\r\n\r\n")
        threading.Thread(target=self._pipe, args=(upstream, client, False), daemon=True).start()
        self._pipe(client, upstream, True)


def test_https_through_a_proxy_tunnel(moto_endpoint: str, bucket: str, tmp_path: Path,
                                      monkeypatch: pytest.MonkeyPatch) -> None:
    """HTTPS_PROXY tunnels with CONNECT; TLS (with the CA bundle) runs inside the tunnel."""
    ca, server = _self_signed(tmp_path)
    proxy = ConnectProxy()
    try:
        with relay(moto_endpoint, tls=server) as r:
            monkeypatch.setenv("AWS_CA_BUNDLE", str(ca))
            monkeypatch.setenv("HTTPS_PROXY", proxy.url())
            monkeypatch.setenv("NO_PROXY", "")
            store = S3Store(s3_client(r.url("https")), bucket, "ds")
            store.put("cone_img/t.jpg", b"tunnelled")
            assert store.read("cone_img/t.jpg") == b"tunnelled"
        assert proxy.tunnels and all(t.startswith(f"CONNECT 127.0.0.1:{r.port} HTTP/".encode())
                                     for t in proxy.tunnels)
        assert b"tunnelled" not in proxy.take()  # the proxy saw TLS only
    finally:
        proxy.stop()


def test_an_https_proxy_is_a_clear_error(moto_endpoint: str, bucket: str,
                                         monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("HTTP_PROXY", "https://127.0.0.1:9")
    monkeypatch.setenv("NO_PROXY", "")
    with pytest.raises(StoreError, match="only http:// proxies"):
        S3Store(s3_client(moto_endpoint), bucket, "ds").read("a")


def test_retries_come_from_boto3s_configuration() -> None:
    """The attempts of boto3's Config decide how often a failing endpoint is tried before the
    store gives up."""
    import boto3
    from botocore.config import Config

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        dead = s.getsockname()[1]
    with relay(f"http://127.0.0.1:{dead}") as r:  # accepts, then hangs up: nothing behind it
        for attempts in (1, 3):
            before = r.connections
            store = S3Store(boto3.client("s3", endpoint_url=r.url(), config=Config(
                retries={"total_max_attempts": attempts}, s3={"addressing_style": "path"})),
                "cones", "ds")
            with pytest.raises(StoreUnavailable, match=r.url()):
                store.read("a")
            assert r.connections - before == attempts


def test_listing_pages_follow_continuation_tokens(moto_endpoint: str, bucket: str) -> None:
    store = S3Store(s3_client(moto_endpoint), bucket, "ds")
    keys = [f"claims/{i:04d}.json" for i in range(1003)]  # past one page of 1,000
    client = s3_client(moto_endpoint)
    for k in keys:
        client.put_object(Bucket=bucket, Key=f"ds/{k}", Body=b"1")
    assert list(store.list("claims/")) == keys
    assert list(store.list("claims/", start_after=keys[998])) == keys[999:]
    store.delete_many(keys)
    assert list(store.list("claims/")) == []


def test_credentials_are_not_resolved_again_per_request(moto_endpoint: str, bucket: str,
                                                       monkeypatch: pytest.MonkeyPatch) -> None:
    """The resolver runs once per process; only freezing happens per request."""
    import botocore.session

    store = S3Store(s3_client(moto_endpoint), bucket, "ds")
    calls = []
    real = botocore.session.Session.get_credentials
    monkeypatch.setattr(botocore.session.Session, "get_credentials",
                        lambda self: (calls.append(1), real(self))[1])
    for i in range(5):
        store.put(f"k{i}", json.dumps(i).encode())
    assert len(calls) == 1
