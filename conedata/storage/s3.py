"""A store in an S3 bucket under a prefix: conditional writes are S3's conditional PUT.

One path for every endpoint, AWS as SeaweedFS, MinIO or moto's server: the requests of
`s3http.Transport`, signed by botocore and configured as boto3 would be. boto3's own request
pipeline (models, validation, events, response parsing) costs several times the client CPU of
these few plain requests; the boto3 client given to S3Store is read for its configuration only.
"""

from __future__ import annotations

import base64
import hashlib
import os
import re
import threading
import uuid
from collections.abc import Iterator, Sequence
from typing import Any
from urllib.parse import quote, unquote_plus, urlsplit
from xml.etree import ElementTree
from xml.sax.saxutils import escape

from conedata.storage.protocol import (
    Entry,
    NotAStore,
    NotFound,
    PreconditionFailed,
    StoreError,
    StoreUnavailable,
    TooLarge,
    check_key,
    check_prefix,
    md5_etag,
    norm_etag,
)
from conedata.storage.s3http import BodyTooLarge, Transport

# boto3's own pool in s3_client (tools that upload with the client); the store keeps one
# connection per thread instead.
S3_POOL_SIZE = 64
# User metadata of a conditional PUT: a token per write, so a retried write knows its own object.
WRITE_TOKEN = "conedata-write"


class S3Store:
    """An S3 bucket and prefix. `client` (boto3's, see `s3_client`) is read for its
    configuration only; the store's requests go through `Transport`."""

    def __init__(self, client: Any, bucket: str, prefix: str = "", *, url: str | None = None):
        if prefix and not prefix.endswith("/"):
            prefix += "/"
        self.client = client
        self.bucket = bucket
        self.prefix = check_prefix(prefix)
        self.url = url or f"s3://{bucket}/{prefix}"
        self.endpoint: str = client.meta.endpoint_url
        self._transport: Transport | None = None
        self._transport_pid = 0
        self._transport_lock = threading.Lock()

    def __repr__(self) -> str:
        return f"S3Store({self.url!r}, endpoint={self.endpoint!r})"

    def _key(self, key: str) -> str:
        return self.prefix + check_key(key)

    def _http(self) -> Transport:
        """This process's transport: a pool from before a fork holds the parent's sockets."""
        transport = self._transport
        if transport is None or self._transport_pid != os.getpid():
            with self._transport_lock:
                if self._transport is None or self._transport_pid != os.getpid():
                    self._transport = Transport(self)
                    self._transport_pid = os.getpid()
                transport = self._transport
        return transport

    def _send(self, method: str, key: str | None, headers: dict[str, str] | None = None,
              body: bytes = b"", *, query: str = "",
              limit: int | None = None) -> tuple[int, Any, bytes]:
        """One request on the object at `key` (the bucket for None); a store error for an
        error answer, except 404 which the caller reads."""
        path = None if key is None else self._key(key)
        status, answer, data = self._http().send(method, path, headers or {}, body, query,
                                                 limit=limit)
        if status != 404 and not 200 <= status < 300:
            raise self._answer_error(key or self.prefix, _error_code(data), status)
        return status, answer, data

    def _answer_error(self, key: str, code: str, status: int) -> StoreError:
        """The store error an S3 error answer means."""
        if code in ("NoSuchKey", "NotFound") or (status == 404 and not code):
            return NotFound(key)
        if code == "NoSuchBucket":
            return NotAStore(f"bucket {self.bucket!r} does not exist at {self.endpoint}: make it "
                             "with `conedata copy SRC DST --create-bucket` or your S3's own tools")
        if code in ("PreconditionFailed", "ConditionalRequestConflict") or status in (409, 412):
            return PreconditionFailed(f"{key}: {code or status}")
        if code in ("AccessDenied", "InvalidAccessKeyId", "SignatureDoesNotMatch") or status in (
            401,
            403,
        ):
            return StoreError(f"access to {self.url} at {self.endpoint} denied: {code or status}")
        if status >= 500 or code in ("SlowDown", "ServiceUnavailable", "InternalError"):
            return StoreUnavailable(f"S3 at {self.endpoint} failed ({code or status}) for {self.url}")
        return StoreError(f"S3 error {code or status} for {key!r} in {self.url}")

    def _found(self, key: str | None, status: int, data: bytes) -> None:
        """Raise the error of a 404 answer (NotFound, or NotAStore for a missing bucket)."""
        if status == 404:
            raise self._answer_error(key or self.prefix, _error_code(data), status)

    def list(self, prefix: str = "", *, start_after: str | None = None) -> Iterator[str]:
        for entry in self._entries(prefix, start_after):
            yield entry.key

    def entries(self, prefix: str = "") -> Iterator[Entry]:
        yield from self._entries(prefix, None)

    def _entries(self, prefix: str, start_after: str | None) -> Iterator[Entry]:
        """ListObjectsV2 a page at a time, in key order."""
        n = len(self.prefix)
        params = {"list-type": "2", "prefix": self.prefix + check_prefix(prefix),
                  "encoding-type": "url"}
        if start_after:
            params["start-after"] = self.prefix + start_after
        while True:
            query = "&".join(f"{k}={quote(v, safe='-_.~')}" for k, v in sorted(params.items()))
            status, _, body = self._send("GET", None, query=query)
            self._found(None, status, body)
            page, token = parse_listing(body, self.endpoint, self.url)
            for key, size, etag in page:
                yield Entry(key[n:], size, norm_etag(etag))
            if token is None:
                return
            params["continuation-token"] = token

    def get(self, key: str) -> tuple[bytes, str]:
        data, etag = self._get(key, None)
        return data, etag or md5_etag(data)

    def read(self, key: str, *, limit: int | None = None) -> bytes:
        return self._get(key, limit)[0]

    def _get(self, key: str, limit: int | None) -> tuple[bytes, str | None]:
        """The object's bytes and the ETag its answer gave; TooLarge, unread, over `limit`."""
        try:
            status, headers, data = self._send("GET", key, limit=limit)
        except BodyTooLarge as e:
            raise TooLarge(key, e.size) from None
        self._found(key, status, data)
        return data, norm_etag(headers.get("etag"))

    def _head(self, key: str) -> tuple[str | None, str | None] | None:
        """(ETag, write token) of the object at `key` from one HEAD; None if there is none."""
        status, headers, _ = self._send("HEAD", key)
        if status == 404:
            return None
        return norm_etag(headers.get("etag")), headers.get(f"x-amz-meta-{WRITE_TOKEN}")

    def etag(self, key: str) -> str | None:
        head = self._head(key)
        return head[0] if head else None

    def put(self, key: str, data: bytes, *, if_match: str | None = None,
            if_none_match: bool = False, durable: bool = True) -> str:
        # durable is moot: S3 acknowledges a PUT only once it is stored
        # A PUT whose answer was lost is sent again, and the retry then meets the object its
        # first attempt stored and fails its condition. A token per conditional write, in the
        # object's metadata, tells that object apart.
        token = uuid.uuid4().hex if if_none_match or if_match is not None else None
        try:
            return self._put(key, data, if_match, if_none_match, token)
        except PreconditionFailed:
            stored = self._written_by(key, token)
            if stored == md5_etag(data):
                return stored
            if stored is not None:
                # This write's own object, cut short: SeaweedFS keeps an upload whose connection
                # dropped after its headers as an empty object. Nobody wrote since: replace it.
                return self.put(key, data, if_match=stored)
            raise

    def _put(self, key: str, data: bytes, if_match: str | None, if_none_match: bool,
             token: str | None) -> str:
        headers: dict[str, str] = {}
        if if_none_match:
            headers["If-None-Match"] = "*"
        if if_match is not None:
            headers["If-Match"] = f'"{norm_etag(if_match)}"'
        if token is not None:
            headers[f"x-amz-meta-{WRITE_TOKEN}"] = token
        status, answer, body = self._send("PUT", key, headers, data)
        if status == 404 and if_match is not None and _error_code(body) != "NoSuchBucket":
            # S3 answers If-Match on a missing key with 404; the condition failed all the same.
            raise PreconditionFailed(f"{key} does not exist (expected ETag {if_match})")
        self._found(key, status, body)
        return norm_etag(answer.get("etag")) or md5_etag(data)

    def _written_by(self, key: str, token: str | None) -> str | None:
        """The object's ETag if this write (`token`) is what the store holds now, else None."""
        if token is None:
            return None
        head = self._head(key)
        return head[0] if head and head[1] == token else None

    def delete(self, key: str, *, if_match: str | None = None) -> None:
        if if_match is None:
            # S3 DELETE answers 204 for a missing key; look first so both stores agree.
            if self.etag(key) is None:
                raise NotFound(key)
            status, _, body = self._send("DELETE", key)
            self._found(key, status, body)
            return
        try:
            status, _, body = self._send("DELETE", key, {"If-Match": f'"{norm_etag(if_match)}"'})
            self._found(key, status, body)
        except PreconditionFailed:
            # Some servers answer a missing key with 412 too; tell the two apart as locally.
            if self.etag(key) is None:
                raise NotFound(key) from None
            raise

    def create_bucket(self) -> bool:
        """Make the bucket unless these credentials can already reach it; True if this made it."""
        status, _, _ = self._http().send("HEAD", None, {}, b"", "", limit=None)
        if 200 <= status < 300:
            return False
        region = self._http().region
        body = b"" if region == "us-east-1" else (  # AWS wants any other region named
            '<CreateBucketConfiguration xmlns="http://s3.amazonaws.com/doc/2006-03-01/">'
            f"<LocationConstraint>{escape(region)}</LocationConstraint>"
            "</CreateBucketConfiguration>").encode()
        status, _, data = self._http().send("PUT", None, {}, body, "", limit=None)
        code = _error_code(data)
        if 200 <= status < 300 or code == "BucketAlreadyOwnedByYou":  # made meanwhile
            return 200 <= status < 300
        if code == "BucketAlreadyExists":
            raise StoreError(f"bucket {self.bucket!r} at {self.endpoint} belongs to someone "
                             "else: pick another name")
        raise self._answer_error(self.prefix, code, status)

    def delete_many(self, keys: Sequence[str]) -> None:
        for i in range(0, len(keys), 1000):  # S3's limit per DeleteObjects request
            batch = keys[i:i + 1000]
            body = ("<Delete><Quiet>true</Quiet>" + "".join(
                f"<Object><Key>{escape(self._key(k))}</Key></Object>" for k in batch)
                + "</Delete>").encode()
            # DeleteObjects must carry a checksum of its body; Content-MD5 every server knows.
            md5 = base64.b64encode(hashlib.md5(body, usedforsecurity=False).digest()).decode()
            status, _, answer = self._send("POST", None, {"Content-MD5": md5}, body, query="delete")
            self._found(None, status, answer)
            failed = re.findall(rb"<Error>.*?</Error>", answer, re.S)
            if failed:
                first = failed[0].decode(errors="replace")
                raise StoreUnavailable(
                    f"cannot delete {len(failed)} of {len(batch)} objects in {self.url}: "
                    f"{_tag(first, 'Key')}: {_tag(first, 'Code')} {_tag(first, 'Message')}".rstrip())


def _tag(xml: str, name: str) -> str:
    found = re.search(f"<{name}>([^<]*)</{name}>", xml)
    return found.group(1) if found else ""


def _error_code(data: bytes) -> str:
    """The <Code> of an S3 error answer, or ""."""
    found = re.search(rb"<Code>([^<]*)</Code>", data or b"")
    return found.group(1).decode(errors="replace") if found else ""


def parse_listing(body: bytes, endpoint: str,
                  url: str) -> tuple[list[tuple[str, int, str | None]], str | None]:
    """One ListObjectsV2 answer: its (key, size, ETag) and the continuation token if truncated.

    botocore's parser runs dateutil on every timestamp, a large part of a build's start on a big
    store; ElementTree's does not.
    """
    try:
        root = ElementTree.fromstring(body)
    except ElementTree.ParseError as e:
        raise StoreUnavailable(f"S3 at {endpoint} answered a listing of {url} that is not "
                               f"XML: {e}") from e
    ns = root.tag[:root.tag.find("}") + 1]  # "{...}" of S3's namespace, or none
    # Keys come %-encoded ('+' a space), as the listing asks, if the answer says it obliged.
    decode = unquote_plus if root.findtext(f"{ns}EncodingType") == "url" else str
    page = [(decode(item.findtext(f"{ns}Key") or ""), int(item.findtext(f"{ns}Size") or 0),
             item.findtext(f"{ns}ETag")) for item in root.iterfind(f"{ns}Contents")]
    token = root.findtext(f"{ns}NextContinuationToken")
    truncated = root.findtext(f"{ns}IsTruncated") == "true" and bool(token)
    return page, token if truncated else None


def s3_client(endpoint_url: str | None = None, *, pool_size: int = S3_POOL_SIZE) -> Any:
    """A boto3 S3 client sized for concurrent work, failing fast on a dead endpoint: S3Store
    takes its configuration, and tests and tools make buckets with it."""
    import boto3
    from botocore.config import Config

    aws = not endpoint_url or (urlsplit(endpoint_url).hostname or "").endswith(".amazonaws.com")
    config = Config(
        max_pool_connections=pool_size,
        connect_timeout=3,
        read_timeout=30,
        retries={"max_attempts": 3, "mode": "standard"},
        # Off AWS, bucket names as host names need DNS nobody set up.
        s3={"addressing_style": "auto" if aws else "path"},
        # Signing the payload hash keeps SeaweedFS and moto happy without chunked trailers.
        request_checksum_calculation="when_required",
        response_checksum_validation="when_required",
    )
    return boto3.client("s3", endpoint_url=endpoint_url, config=config)
