"""A real S3-compatible server on this machine (moto's standalone server), for the
tests and benchmarks/batch.py: what s3:// inputs and outputs meet on a cluster."""
import contextlib
import os
import socket
import subprocess
import sys
import time
import urllib.request

CREDENTIALS = {"AWS_ACCESS_KEY_ID": "testing", "AWS_SECRET_ACCESS_KEY": "testing", "AWS_DEFAULT_REGION": "us-east-1"}


@contextlib.contextmanager
def s3_server():
    """Start moto_server on a free port; yields the environment that points boto (and
    so s3fs, in this process and in the Dask workers it starts) at it."""
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    server = subprocess.Popen([sys.executable, "-m", "moto.server", "-H", "127.0.0.1", "-p", str(port)],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    endpoint = f"http://127.0.0.1:{port}"
    try:
        for _ in range(200):
            with contextlib.suppress(OSError):
                urllib.request.urlopen(endpoint, timeout=1)
                break
            if server.poll() is not None:
                raise RuntimeError("moto_server did not start")
            time.sleep(0.1)
        yield {**CREDENTIALS, "AWS_ENDPOINT_URL": endpoint}
    finally:
        server.terminate()
        server.wait(10)


@contextlib.contextmanager
def environment(variables):
    """os.environ with `variables` set, restored after (the s3fs instances cached
    meanwhile are dropped, so that none outlives its server)."""
    import fsspec

    saved = {name: os.environ.get(name) for name in variables}
    os.environ.update(variables)
    try:
        yield
    finally:
        for name, value in saved.items():
            if value is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = value
        fsspec.get_filesystem_class("s3").clear_instance_cache()
