"""The cluster survives its faults: a real ``dask scheduler`` and workers without nannies (a
killed worker stays dead, as a lost node does) behind a real ``vocabtree serve --dask``."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading

import httpx
import pytest
from conftest import (
    dask_cluster,
    dask_scheduler,
    dask_worker,
    free_port,
    images,
    run,
    stop_cluster,
    wait_until,
)

import vocabtree as vt

pytestmark = pytest.mark.slow  # a cluster and a server


def query(url: str, image: str) -> httpx.Response:
    with open(image, "rb") as f:
        return httpx.post(f"{url}/api/query", params={"verify": "false"},
                          files={"image": ("q.jpg", f.read(), "image/jpeg")}, timeout=60)


def ranking(response: httpx.Response) -> list[tuple[str, float]]:
    assert response.status_code == 200, response.text
    return [(r["path"], round(r["score"], 5)) for r in response.json()["results"]]


def test_replicas_fail_over_shards_reopen_answer_503_while_none_is_left_and_recover(vocab, image_dir,
                                                                                    tmp_path):
    """Three workers, two replicas of each of three shards: a worker killed while a client
    queries, and not one query fails; an upload is found from every replica. Every worker
    killed: 503 with Retry-After naming the shard, and the health route lists the shards that
    are down. A new worker, then a new scheduler: the service answers again on its own, with the
    same rankings, without a restart."""
    db = tmp_path / "db"
    run("add", db, *images(image_dir)[:6], "--vocab", vocab, "--shards", "3")
    (tmp_path / "key").write_text("k3y\n")
    address, procs = dask_cluster(3, nanny=False)
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    server = subprocess.Popen([sys.executable, "-m", "vocabtree.cli", "serve", str(db), "--port", str(port),
                               "--dask", address, "--replicas", "2", "--api-key-file", str(tmp_path / "key")],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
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

        answers: list[int] = []
        stop = threading.Event()

        def client() -> None:
            while not stop.is_set():
                answers.append(query(url, probe).status_code)

        asking = threading.Thread(target=client)
        asking.start()
        assert wait_until(lambda: len(answers) >= 3, 60)
        os.kill(procs[1].pid, signal.SIGKILL)  # a node lost while a client queries
        procs[1].wait()
        seen = len(answers)
        assert wait_until(lambda: len(answers) >= seen + 6, 60)
        stop.set()
        asking.join()
        assert answers and set(answers) == {200}, answers
        assert ranking(query(url, probe)) == before

        new = images(image_dir)[7]  # written once, to the shard's files; each replica follows
        with open(new, "rb") as f:
            added = httpx.post(f"{url}/api/images", files={"images": ("new.jpg", f.read(), "image/jpeg")},
                               headers={"Authorization": "Bearer k3y"}, timeout=60)
        assert added.status_code == 200, added.text
        assert all(ranking(query(url, new))[0][0] == "new.jpg" for _ in range(4))
        before = ranking(query(url, probe))

        for p in procs[2:4]:  # no worker left
            os.kill(p.pid, signal.SIGKILL)
            p.wait()
        down = query(url, probe)
        assert down.status_code == 503 and down.headers["Retry-After"]
        assert "shard unavailable" in down.json()["error"] and str(tmp_path) not in down.json()["error"]
        health = httpx.get(f"{url}/api/health", timeout=60)
        assert health.status_code == 503 and health.json()["status"] == "degraded"
        assert health.json()["unavailable"] and all(m.startswith("db/shard-")
                                                    for m in health.json()["unavailable"]), health.json()

        procs.append(dask_worker(address, nanny=False))
        assert wait_until(lambda: query(url, probe).status_code == 200, 60)
        assert ranking(query(url, probe)) == before
        assert httpx.get(f"{url}/api/health").json()["status"] == "ok"

        for p in procs:  # the scheduler restarted (a dask worker ends with its scheduler)
            p.kill()
            p.wait()
        procs[:] = [dask_scheduler(int(address.rsplit(":", 1)[1])), dask_worker(address, nanny=False)]
        assert wait_until(lambda: query(url, probe).status_code == 200, 90)
        assert ranking(query(url, probe)) == before
    finally:
        server.terminate()
        _, err = server.communicate(timeout=60)
        stop_cluster(address, procs)
    assert "Traceback" not in err, err
    assert "a replica's worker was lost" in err and "made again" in err, err


def test_opening_on_a_cluster_without_workers_is_a_one_line_error(vocab, image_dir, tmp_path, monkeypatch):
    """No worker to take a shard: opening waits SHARD_OPEN_WAIT seconds, then says so in one line
    (the command's exit status 1), instead of waiting for ever."""
    from vocabtree.distributed import replicas
    from vocabtree.errors import Unavailable

    run("add", tmp_path / "db", *images(image_dir)[:2], "--vocab", vocab)
    address, procs = dask_cluster(0)
    monkeypatch.setattr(replicas, "SHARD_OPEN_WAIT", 1.0)
    try:
        with pytest.raises(Unavailable, match=r"db: shard unavailable \(no Dask worker took it; are workers "
                                              r"running\? within 1 s\)"):
            vt.open_database(tmp_path / "db", dask=address)
    finally:
        stop_cluster(address, procs)
