"""The cluster survives its faults: a real ``dask scheduler`` and workers without nannies (a
killed worker stays dead, as a lost node does) behind a real ``vocabtree serve --dask``."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time

import httpx
import pytest
from conftest import dask_cluster, dask_worker, free_port, images, run, stop_cluster, wait_until

pytestmark = pytest.mark.slow  # a cluster and a server


def query(url: str, image: str) -> httpx.Response:
    with open(image, "rb") as f:
        return httpx.post(f"{url}/api/query", params={"verify": "false"},
                          files={"image": ("q.jpg", f.read(), "image/jpeg")}, timeout=60)


def ranking(response: httpx.Response) -> list[tuple[str, float]]:
    assert response.status_code == 200, response.text
    return [(r["path"], round(r["score"], 5)) for r in response.json()["results"]]


def test_lost_workers_reopen_their_shards_answer_503_while_none_is_left_and_recover(vocab, image_dir,
                                                                                   tmp_path):
    """A worker killed: its shards open again on the other and every query is answered, as before.
    Every worker killed: 503 with Retry-After naming the shard, and the health route says which
    shards are down. A new worker: the service answers again on its own, with the same rankings."""
    db = tmp_path / "db"
    run("add", db, *images(image_dir), "--vocab", vocab, "--shards", "3")
    address, procs = dask_cluster(2, nanny=False)
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    server = subprocess.Popen([sys.executable, "-m", "vocabtree.cli", "serve", str(db), "--port", str(port),
                               "--dask", address], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        def listening() -> bool:
            try:
                socket.create_connection(("127.0.0.1", port), timeout=1).close()
                return True
            except OSError:
                return server.poll() is not None
        assert wait_until(listening, 120) and server.poll() is None
        probe = images(image_dir)[1]
        before = ranking(query(url, probe))

        os.kill(procs[1].pid, signal.SIGKILL)  # a node lost: its shards open on the other worker
        procs[1].wait()
        assert ranking(query(url, probe)) == before
        assert httpx.get(f"{url}/api/health").json()["status"] == "ok"

        os.kill(procs[2].pid, signal.SIGKILL)  # no worker left
        procs[2].wait()
        down = query(url, probe)
        assert down.status_code == 503 and down.headers["Retry-After"]
        assert "shard unavailable" in down.json()["error"] and str(tmp_path) not in down.json()["error"]
        health = httpx.get(f"{url}/api/health", timeout=60)
        assert health.status_code == 503 and health.json()["status"] == "degraded"
        assert all(m.startswith("db/shard-") for m in health.json()["unavailable"]), health.json()

        procs.append(dask_worker(address, nanny=False))
        started = time.monotonic()
        assert wait_until(lambda: query(url, probe).status_code == 200, 60)
        assert time.monotonic() - started <= 30  # the worker's start included
        assert ranking(query(url, probe)) == before
        assert httpx.get(f"{url}/api/health").json()["status"] == "ok"
    finally:
        server.terminate()
        _, err = server.communicate(timeout=60)
        stop_cluster(address, procs)
    assert "Traceback" not in err, err
