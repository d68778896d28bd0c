"""A real S3 protocol server on loopback for the tests (moto's server mode), and a client.

    from tests.s3_server import s3_server  # pytest fixture: yields S3Endpoint

The server speaks the S3 REST protocol over HTTP on 127.0.0.1 (multipart upload, object
metadata, ``IfNoneMatch`` conditional put answering 412, range GET); the tests talk to it
with boto3 exactly as the product would to MinIO or AWS. Credentials are fake and live
only in the fixture's environment.
"""

from __future__ import annotations

import socket
from dataclasses import dataclass

import pytest

#: Fake credentials for the loopback server (moto accepts any).
FAKE_KEY_ID, FAKE_SECRET = "testing-key-id", "testing-secret-never-logged"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@dataclass(frozen=True)
class S3Endpoint:
    url: str

    def client(self):
        from telemetry.bucket import make_client

        return make_client(endpoint_url=self.url, region="us-east-1")

    def create_bucket(self, name: str) -> str:
        self.client().create_bucket(Bucket=name)
        return name


@pytest.fixture
def s3_server(monkeypatch):
    """A moto S3 server on a free loopback port, with fake credentials in the environment;
    stopped after the test."""
    from moto.server import ThreadedMotoServer

    monkeypatch.setenv("AWS_ACCESS_KEY_ID", FAKE_KEY_ID)
    monkeypatch.setenv("AWS_SECRET_ACCESS_KEY", FAKE_SECRET)
    monkeypatch.setenv("AWS_DEFAULT_REGION", "us-east-1")
    monkeypatch.delenv("AWS_PROFILE", raising=False)
    port = _free_port()
    server = ThreadedMotoServer(ip_address="127.0.0.1", port=port, verbose=False)
    server.start()
    url = f"http://127.0.0.1:{port}"
    # moto keeps its buckets in process-wide state, across servers: every test starts empty
    import urllib.request

    urllib.request.urlopen(urllib.request.Request(f"{url}/moto-api/reset", method="POST"), timeout=10).read()
    try:
        yield S3Endpoint(url)
    finally:
        server.stop()
