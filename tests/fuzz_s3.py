"""The s3 kind of the fuzz harness (tests/fuzz_cases.py): a moto S3 server on the loopback, as
tests/test_object_store.py starts one, and a case's runs uploaded to it and hashed there."""

from __future__ import annotations

import contextlib
import hashlib
import os
from pathlib import Path


def upload(runs: Path, url: str) -> None:
    import s3fs

    fs = s3fs.S3FileSystem(use_listings_cache=False)
    fs.pipe({f"{url.removeprefix('s3://')}/{p.relative_to(runs).as_posix()}": p.read_bytes()
             for p in runs.rglob("*") if p.is_file()})


def objects(url: str) -> dict[str, str]:
    import s3fs

    fs = s3fs.S3FileSystem(use_listings_cache=False)
    keys = fs.find(url.removeprefix("s3://"))
    return {k: hashlib.sha1(v).hexdigest() for k, v in fs.cat(keys).items()} if keys else {}


AWS = ("AWS_ENDPOINT_URL", "AWS_ACCESS_KEY_ID", "AWS_SECRET_ACCESS_KEY", "AWS_DEFAULT_REGION",
       "AWS_PROFILE", "AWS_SESSION_TOKEN", "AWS_CONFIG_FILE", "AWS_SHARED_CREDENTIALS_FILE")


@contextlib.contextmanager
def s3_server(scratch: Path, bucket: str = "fuzz-runs"):
    """A moto S3 server on a free loopback port (as tests/test_object_store.py starts one),
    found through ``AWS_ENDPOINT_URL``, with one bucket; yields ``s3://bucket``."""
    import logging
    import socket

    import s3fs
    from moto.server import ThreadedMotoServer

    logging.getLogger("werkzeug").setLevel(logging.ERROR)
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    server = ThreadedMotoServer(ip_address="127.0.0.1", port=port, verbose=False)
    server.start()
    saved = {k: os.environ.get(k) for k in AWS}
    for key in AWS:
        os.environ.pop(key, None)
    empty = scratch / "no-aws-config"
    os.environ.update(AWS_ENDPOINT_URL=f"http://127.0.0.1:{port}", AWS_ACCESS_KEY_ID="testing",
                      AWS_SECRET_ACCESS_KEY="testing", AWS_DEFAULT_REGION="us-east-1",
                      AWS_CONFIG_FILE=str(empty), AWS_SHARED_CREDENTIALS_FILE=str(empty))
    s3fs.S3FileSystem.clear_instance_cache()
    s3fs.S3FileSystem().mkdir(bucket)
    try:
        yield f"s3://{bucket}"
    finally:
        s3fs.S3FileSystem.clear_instance_cache()
        server.stop()
        for key, value in saved.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value
