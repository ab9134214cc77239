"""``vocabtree serve``: the API through FastAPI's TestClient, the real server on uvicorn
as a subprocess, and the page in headless Chromium."""

from __future__ import annotations

import http.client
import json
import shutil
import socket
import subprocess
import sys
import threading
import time

import cv2
import numpy as np
import pytest
from conftest import free_port, png_header_only, run, textured
from fastapi.testclient import TestClient

import vocabtree as vt
from vocabtree.config import ServeConfig
from vocabtree.serve import Service, create_app

KEY = "correct horse battery staple"
AUTH = {"Authorization": f"Bearer {KEY}"}


@pytest.fixture
def served(ukb56d, tmp_path):
    """A copy of the ukb56+d database behind a TestClient, writes with ``KEY``."""
    db = tmp_path / "db"
    shutil.copytree(ukb56d["db"], db)
    service = Service(db, ServeConfig(write_wait=0.2), api_key=KEY)
    with TestClient(create_app(service)) as client:
        client.db_path = db
        yield client
    service.close()


def jpeg(img: np.ndarray) -> bytes:
    return cv2.imencode(".jpg", img)[1].tobytes()


def state(path) -> tuple[int, list[str]]:
    """Images, and the array files (every commit writes new ones)."""
    with vt.Database.open(path) as db:
        return len(db), sorted(p.name for p in (path / "data").iterdir())


def upload(client, name: str, image: bytes, headers=AUTH, **kw):
    return client.post("/api/images", headers=headers, files=[("images", (name, image, "image/jpeg"))], **kw)


def post_image(client, data: bytes, **params):
    return client.post("/api/query", params=params, files={"image": ("q.jpg", data, "image/jpeg")})


# ---------------------------------------------------------------------------- the API

def test_query_answers_what_query_json_answers(served, ukb56d):
    """Must show: ids, order and scores (to 1e-5) of ``query --json``, with and without verify."""
    images = ukb56d["images"]
    for verify, chosen in ((False, images), (True, images[::5])):
        flags = ["--verify"] if verify else ["--no-verify"]
        cli = [json.loads(line)["results"] for line in
               run("query", ukb56d["db"], *chosen, "--json", *flags).stdout.splitlines()]
        for path, expected in zip(chosen, cli, strict=True):
            got = post_image(served, path.read_bytes(), verify=str(verify).lower())
            assert got.status_code == 200, got.text
            results = got.json()["results"]
            assert [r["id"] for r in results] == [r["id"] for r in expected]
            for r, e in zip(results, expected, strict=True):
                assert r["path"] == e["path"] and r["score"] == pytest.approx(e["score"], abs=1e-5)
                if verify:
                    assert (r["inliers"], r["verified"]) == (e["inliers"], e["verified"])
                    assert (r["model"] or {}).get("type") == (e["model"] or {}).get("type")
                    assert len(r["matches"]) == r["inliers"]
    # the raw body is the same query as the multipart field
    data = images[0].read_bytes()
    raw = served.post("/api/query", content=data, headers={"content-type": "image/jpeg"}).json()
    assert [r["id"] for r in raw["results"]] == [r["id"] for r in post_image(served, data).json()["results"]]
    assert set(raw["timing_ms"]) >= {"decode", "extract", "quantize", "score", "total"}


def test_verified_results_carry_the_query_outline(served, ukb56d):
    img = cv2.imread(str(ukb56d["images"][8]))
    h, w = img.shape[:2]
    m = cv2.getRotationMatrix2D((w / 2, h / 2), 20, 0.8)
    view = cv2.warpAffine(img, m, (w, h), borderMode=cv2.BORDER_REFLECT)
    r = post_image(served, jpeg(view), verify="true", top=3).json()["results"][0]
    assert r["id"] == 8 and r["verified"] and r["model"]["type"] == "homography"
    # the view is the image warped by m, so the view's corners map back through m's inverse
    inv = cv2.invertAffineTransform(m)
    corners = np.array([[-0.5, -0.5], [w - 0.5, -0.5], [w - 0.5, h - 0.5], [-0.5, h - 0.5]])
    truth = (np.c_[corners + 0.5, np.ones(4)] @ inv.T) - 0.5
    assert np.abs(np.array(r["polygon"]) - truth).max() < 6.0
    q, d = np.array(r["matches"])[:, :2], np.array(r["matches"])[:, 2:]
    assert np.median(np.linalg.norm((np.c_[q, np.ones(len(q))] @ inv.T) - d, axis=1)) < 3.0


HOSTILE = {
    "empty body": (b"", 400),
    "a text file": (b"just some words, no picture\n" * 20, 415),
    "a truncated JPEG": (None, 400),
    "a 30000x30000 PNG header": (png_header_only(30000, 30000), 413),
    "a 1x1 image": (cv2.imencode(".png", np.zeros((1, 1, 3), np.uint8))[1].tobytes(), 400),
    "a 100 MB body": (b"\xff\xd8" + bytes(100 * 2**20), 413),
}


@pytest.mark.parametrize("case", list(HOSTILE))
def test_hostile_uploads_get_one_line_4xx_and_change_nothing(served, ukb56d, case):
    data, status = HOSTILE[case]
    if data is None:
        data = ukb56d["images"][3].read_bytes()[:5000]
    before = state(served.db_path)
    for response in (served.post("/api/query", content=data),
                     post_image(served, data),
                     upload(served, "x.jpg", data)):
        assert response.status_code == status, (case, response.text)
        body = response.json()
        assert list(body) == ["error"] and "\n" not in body["error"] and body["error"]
    assert state(served.db_path) == before
    assert served.get("/api/health").json() == {"status": "ok", "images": before[0], "unavailable": []}
    assert post_image(served, ukb56d["images"][1].read_bytes()).status_code == 200


def test_writes_need_the_key_and_reads_do_not(served, ukb56d, tmp_path):
    data = jpeg(textured(21))
    before = state(served.db_path)
    for headers in ({}, {"Authorization": "Bearer wrong"}, {"Authorization": KEY},
                    {"Authorization": "Basic x"}):
        r = upload(served, "n.jpg", data, headers)
        assert r.status_code == 401 and r.headers["www-authenticate"] == "Bearer", r.text
        assert served.delete("/api/images/0", headers=headers).status_code == 401
    assert state(served.db_path) == before
    for path in ("/api/health", "/api/info", "/api/images", "/api/images/0", "/api/images/0/thumbnail", "/"):
        assert served.get(path).status_code == 200, path
    # a server without a key is read-only and says so
    service = Service(served.db_path)
    with TestClient(create_app(service)) as ro:
        assert ro.get("/api/info").json()["writable"] is False
        r = upload(ro, "n.jpg", data)
        assert r.status_code == 403 and "read-only" in r.json()["error"]
    service.close()
    assert state(served.db_path) == before


def test_uploads_are_kept_listed_shown_and_removed(served, ukb56d):
    a, b = jpeg(textured(31)), jpeg(textured(32))
    files = [("images", ("a.jpg", a, "image/jpeg")), ("images", ("b.jpg", b, "image/jpeg")),
             ("images", ("again.jpg", ukb56d["images"][0].read_bytes(), "image/jpeg")),
             ("images", ("notes.txt", b"hello", "text/plain"))]
    r = served.post("/api/images", headers=AUTH, files=files,
                    data={"name": ["first", ""], "metadata": ['{"shop": 7}', "", "", ""]})
    assert r.status_code == 200, r.text
    out = r.json()
    assert len(out["ids"]) == 2 and out["duplicates"] == [{"name": "again.jpg", "id": 0}]
    assert [(s["name"], s["code"]) for s in out["skipped"]] == [("notes.txt", "not_image")]
    first, second = out["ids"]
    meta = served.get(f"/api/images/{first}").json()
    assert meta["path"] == "first" and meta["metadata"] == {"shop": 7} and meta["kept"]
    assert served.get(f"/api/images/{second}").json()["path"] == "b.jpg"
    assert served.get(f"/api/images/{first}/file").content == a
    # found by a query, shown as a thumbnail made once
    assert post_image(served, a).json()["results"][0]["id"] == first
    thumb = served.get(f"/api/images/{first}/thumbnail")
    assert thumb.headers["content-type"] == "image/jpeg"
    small = cv2.imdecode(np.frombuffer(thumb.content, np.uint8), cv2.IMREAD_COLOR)
    assert max(small.shape[:2]) == 256
    made = list((served.db_path / "thumbnails").rglob("*.jpg"))
    assert len(made) == 1 and served.get(f"/api/images/{first}/thumbnail").content == thumb.content
    page = served.get("/api/images", params={"offset": 90, "limit": 10}).json()
    assert page["total"] == 95 and [i["id"] for i in page["images"]] == [90, 91, 92, first, second]
    # removal drops the kept bytes; unknown ids are 404
    kept = list((served.db_path / "originals").rglob("*"))
    assert served.delete(f"/api/images/{first}", headers=AUTH).json() == {"removed": [first], "images": 94}
    assert len(list((served.db_path / "originals").rglob("*"))) == len(kept) - 1
    for path in (f"/api/images/{first}", f"/api/images/{first}/thumbnail", "/api/images/12345"):
        assert served.get(path).status_code == 404
    assert served.delete("/api/images/12345", headers=AUTH).status_code == 404
    r = upload(served, "c.jpg", a, data={"metadata": "[1, 2]"})
    assert r.status_code == 400 and "metadata must be a JSON object" in r.json()["error"]


def test_parameters_and_unknown_routes_are_one_line_errors(served, ukb56d):
    data = ukb56d["images"][0].read_bytes()
    for params, word in (({"top": 0}, "top"), ({"top": "many"}, "top"), ({"min_score": "x"}, "min_score")):
        r = post_image(served, data, **params)
        assert r.status_code == 400 and word in r.json()["error"], r.text
    r = post_image(served, data, min_score=0.5).json()["results"]
    assert r and all(h["score"] >= 0.5 for h in r)
    r = served.post("/api/query", files={"other": ("q.jpg", data, "image/jpeg")})
    assert r.status_code == 400 and "'image'" in r.json()["error"]
    assert served.get("/nowhere").json() == {"error": "/nowhere: Not Found"}
    spec = served.get("/openapi.json").json()
    assert {"/api/query", "/api/images", "/api/images/{image_id}/thumbnail", "/api/info"} <= set(
        spec["paths"])
    assert "multipart/form-data" in spec["paths"]["/api/query"]["post"]["requestBody"]["content"]
    assert served.get("/docs").status_code == 200


@pytest.fixture
def small(vocab, image_dir, tmp_path):
    """A database of the eight synthetic images (added from a copy of their folder) behind a
    TestClient with the default settings, writes with ``KEY``."""
    shutil.copytree(image_dir, tmp_path / "imgs")
    db = tmp_path / "srv" / "db"
    run("add", db, tmp_path / "imgs", "--vocab", vocab)
    service = Service(db, api_key=KEY)
    with TestClient(create_app(service)) as client:
        client.db_path = db
        yield client
    service.close()


def test_parallel_uploads_all_commit_and_an_outside_add_gets_in(small, image_dir, tmp_path):
    """16 single-image uploads at once at the default --write-wait: every one 200, the writer
    lock held only for the commit (``timing_ms.locked``); a ``vocabtree add`` from another
    process meanwhile succeeds."""
    shutil.copy(image_dir / "scene0_a.jpg", tmp_path / "outside.jpg")
    cv2.imwrite(str(tmp_path / "outside.jpg"), cv2.flip(cv2.imread(str(tmp_path / "outside.jpg")), 1))
    answers: dict[int, object] = {}

    def send(k):
        answers[k] = upload(small, f"p{k}.jpg", jpeg(textured(100 + k)))

    threads = [threading.Thread(target=send, args=(k,)) for k in range(16)]
    for t in threads:
        t.start()
    outside = run("add", small.db_path, tmp_path / "outside.jpg", process=True, ok=False)
    for t in threads:
        t.join()
    assert outside.returncode == 0 and "added 1" in outside.stdout + outside.stderr, outside.stderr
    assert sorted(r.status_code for r in answers.values()) == [200] * 16, [r.text for r in answers.values()]
    ids = sorted(i for r in answers.values() for i in r.json()["ids"])
    assert len(ids) == 16 and small.get("/api/health").json()["images"] == 8 + 16 + 1
    for r in answers.values():
        t = r.json()["timing_ms"]
        assert set(t) == {"extract", "locked"} and t["locked"] > 0
    assert upload(small, "again.jpg", jpeg(textured(100))).json()["duplicates"][0]["id"] in ids


def test_deep_metadata_and_bad_ids_are_400s_and_change_nothing(small):
    before = state(small.db_path)
    deep = ("[" * 100_000, '{"a": ' * 100_000 + "1" + "}" * 100_000, '{"a": ' + "[" * 40 + "]" * 40 + "}")
    for meta in deep:
        r = upload(small, "deep.jpg", jpeg(textured(60)), data={"metadata": meta})
        assert r.status_code == 400 and "nested deeper than 32 levels" in r.json()["error"], r.text[:200]
    r = upload(small, "ok.jpg", jpeg(textured(60)), data={"metadata": '{"s": "[[[[", "a": [[[1]]]}'})
    assert r.status_code == 200 and small.get(f"/api/images/{r.json()['ids'][0]}").json()["metadata"] == {
        "s": "[[[[", "a": [[[1]]]}
    for path in ("/api/images/-1", "/api/images/-1/thumbnail"):
        r = small.get(path)
        assert r.status_code == 400 and r.json() == {"error": "image id '-1' is not ASCII digits"}
    assert small.delete("/api/images/-1", headers=AUTH).status_code == 400
    assert state(small.db_path)[0] == before[0] + 1


def test_listed_rows_are_the_rows_one_image_answers(small):
    r = upload(small, "m.jpg", jpeg(textured(61)), data={"metadata": '{"shop": 7}'})
    new = r.json()["ids"][0]
    rows = small.get("/api/images").json()["images"]
    assert rows == [small.get(f"/api/images/{row['id']}").json() for row in rows]
    assert rows[-1]["id"] == new and rows[-1]["metadata"] == {"shop": 7} and rows[-1]["kept"]
    assert rows[0]["metadata"] is None and not rows[0]["kept"]


def test_a_duplicate_within_one_upload_names_the_id_its_twin_got(small):
    twin = jpeg(textured(63))
    r = small.post("/api/images", headers=AUTH, files=[("images", ("a.jpg", twin, "image/jpeg")),
                                                         ("images", ("b.jpg", twin, "image/jpeg"))])
    assert r.status_code == 200 and r.json()["duplicates"] == [{"name": "b.jpg", "id": r.json()["ids"][0]}]


def test_empty_query_parameters_take_their_defaults(small, image_dir):
    data = (image_dir / "scene1_a.jpg").read_bytes()
    plain = post_image(small, data).json()["results"]
    for params in ({"min_score": ""}, {"top": "", "verify": "", "min_score": ""}):
        r = post_image(small, data, **params)
        assert r.status_code == 200 and r.json()["results"] == plain, r.text
    assert small.get("/api/images", params={"offset": "", "limit": ""}).json()["total"] == 8


def test_errors_name_image_ids_not_the_servers_folders(small, tmp_path, caplog):
    (tmp_path / "imgs" / "scene2_b.jpg").unlink()
    gone = next(r["id"] for r in small.get("/api/images").json()["images"]
                if r["path"].endswith("scene2_b.jpg"))
    with caplog.at_level("WARNING"):
        r = small.get(f"/api/images/{gone}/file")
    assert r.status_code == 404
    assert r.json() == {"error": f"image {gone}: its file is not available to this server"}
    assert str(tmp_path / "imgs" / "scene2_b.jpg") in caplog.text  # the path is in the server's log
    small.app.state.service.config = ServeConfig(write_wait=0.1)
    with vt.Database.open(small.db_path, writable=True):
        r = upload(small, "x.jpg", jpeg(textured(62)))
    assert r.status_code == 503 and str(tmp_path) not in r.json()["error"], r.text
    assert r.json()["error"].startswith("db: another"), r.text


#: Hostile values for every path and query parameter.
FUZZ = ["9223372036854775808", "99999999999999999999999", "-1", "-9223372036854775809", "abc", "",
        "1e3", "nan", "inf", "0x10", "%00", "é", "١", "²", " 1", "1.5", "[1]", "true"]


def test_a_service_starts_on_an_empty_database_and_on_a_full_store(vocab, image_dir, tmp_path):
    """The warm-up before the first query: nothing to query in an empty database; a full store's
    stored descriptors, a compact one's keypoints with stand-in descriptors."""
    img = sorted(image_dir.glob("*.jpg"))[0]
    vt.Database.create(tmp_path / "empty", vocab).close()
    with vt.Database.create(tmp_path / "full", vocab, vt.IndexConfig(keypoints="full")) as db:
        db.add([img])
    for name in ("empty", "full"):
        service = Service(tmp_path / name)
        with TestClient(create_app(service)) as client:
            assert client.get("/api/health").status_code == 200
        service.close()


def test_every_route_answers_hostile_parameters_with_json_and_no_5xx(vocab, image_dir, tmp_path):
    """The route fuzz: every route of the OpenAPI document, each path and query parameter given
    each hostile value (the others left valid), with and without the key; the database unchanged."""
    db = tmp_path / "db"
    paths = sorted(image_dir.glob("*.jpg"))
    run("add", db, *paths, "--vocab", vocab)
    service = Service(db, ServeConfig(write_wait=0.2), api_key=KEY)
    body = paths[0].read_bytes()
    before = state(db)
    with TestClient(create_app(service), raise_server_exceptions=False) as client:
        spec = client.get("/openapi.json").json()
        tried = 0
        for route, methods in spec["paths"].items():
            for method, op in methods.items():
                params = op.get("parameters", [])
                for p in params:
                    for value in FUZZ:
                        path = route.replace("{image_id}", value if p["in"] == "path" else "0")
                        query = {p["name"]: value} if p["in"] == "query" else {}
                        for headers in ({}, AUTH if method == "delete" else {"Authorization": "Bearer no"}):
                            kw = {"content": body, "headers": {**headers, "Content-Type": "image/jpeg"}} \
                                if method == "post" else {"headers": headers}
                            if method == "delete" and path.endswith("/0"):
                                continue  # a valid id: a real delete
                            r = client.request(method.upper(), path, params=query, **kw)
                            tried += 1
                            assert r.status_code < 500, (method, path, query, r.status_code, r.text)
                            if r.status_code >= 400:
                                assert set(r.json()) == {"error"} and "\n" not in r.json()["error"], r.text
    service.close()
    assert tried > 200 and state(db) == before


def test_other_writers_busy_locks_and_concurrent_queries(served, ukb56d, image_dir):
    """Commits of another process show up; a held writer lock is a 503 with Retry-After;
    queries are answered while uploads commit."""
    before = served.get("/api/health").json()["images"]
    run("add", served.db_path, image_dir / "scene0_a.jpg")  # another writer, outside the server
    assert served.get("/api/health").json()["images"] == before + 1
    with vt.Database.open(served.db_path, writable=True):
        r = upload(served, "x.jpg", jpeg(textured(41)))
        assert r.status_code == 503 and r.headers["retry-after"] == "5" and "writing" in r.json()["error"]
    errors, answered = [], []
    query = ukb56d["images"][12].read_bytes()

    def ask():
        for _ in range(4):
            r = post_image(served, query, top=4)
            (answered if r.status_code == 200 and r.json()["results"][0]["id"] == 12 else errors).append(r)

    threads = [threading.Thread(target=ask) for _ in range(2)]
    for t in threads:
        t.start()
    ids = []
    for k in range(3):
        ids += upload(served, f"u{k}.jpg", jpeg(textured(50 + k))).json()["ids"]
    for t in threads:
        t.join()
    assert not errors and len(answered) == 8 and len(ids) == 3
    for k, i in enumerate(ids):
        assert post_image(served, jpeg(textured(50 + k)), top=1).json()["results"][0]["id"] == i


def test_serve_command_errors_and_key_sources(tmp_path, ukb56d, monkeypatch):
    from vocabtree.cli.serve import _loopback

    assert _loopback("127.0.0.1") and _loopback("localhost") and not _loopback("0.0.0.0")
    out = run("serve", tmp_path, ok=False)
    assert out.returncode == 1 and out.stderr.count("\n") == 1 and "not a vocabtree database" in out.stderr
    (tmp_path / "empty.key").write_text("\n")
    out = run("serve", ukb56d["db"], "--api-key-file", tmp_path / "empty.key", ok=False)
    assert out.returncode == 2 and "empty API key file" in out.stderr
    out = run("serve", ukb56d["db"], "--api-key-file", tmp_path / "none.key", ok=False)
    assert out.returncode == 1 and "cannot read the API key" in out.stderr
    out = run("serve", ukb56d["db"], "--port", "70000", ok=False)
    assert out.returncode == 2 and "port" in out.stderr


# ---------------------------------------------------------------------------- the real server

@pytest.fixture
def server(ukb56d, tmp_path):
    """``vocabtree serve`` on uvicorn in its own process, on 127.0.0.1 and a free port."""
    db = tmp_path / "db"
    shutil.copytree(ukb56d["db"], db)
    (tmp_path / "key").write_text(KEY + "\n")
    port = free_port()
    proc = subprocess.Popen([sys.executable, "-m", "vocabtree.cli", "serve", str(db), "--port", str(port),
                             "--api-key-file", str(tmp_path / "key")],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and proc.poll() is None:
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=1):
                break
        except OSError:
            time.sleep(0.2)
    assert proc.poll() is None, proc.stderr.read()
    yield {"url": f"http://127.0.0.1:{port}", "port": port, "db": db, "proc": proc}
    proc.terminate()
    out, err = proc.communicate(timeout=30)
    assert "Traceback" not in err, err


def test_real_server_refuses_a_huge_body_unread_and_keeps_serving(server):
    conn = http.client.HTTPConnection("127.0.0.1", server["port"], timeout=30)
    conn.putrequest("POST", "/api/query")
    conn.putheader("Content-Type", "image/jpeg")
    conn.putheader("Content-Length", str(100 * 2**20))
    conn.endheaders()
    conn.send(b"\xff\xd8" + bytes(65536))  # the rest is never sent: the answer comes first
    r = conn.getresponse()
    assert r.status == 413 and "limit" in json.loads(r.read())["error"]
    conn.close()
    conn = http.client.HTTPConnection("127.0.0.1", server["port"], timeout=30)
    conn.request("GET", "/api/health")
    assert json.loads(conn.getresponse().read())["status"] == "ok"


def test_a_refused_write_is_answered_after_its_body_is_read(server):
    """A client still sending an upload within the limit (urllib sends it all before it reads)
    gets the 401, not a broken pipe; an over-limit body is still refused unread (above)."""
    import urllib.error
    import urllib.request

    boundary = "vocabtree-boundary"
    payload = (f"--{boundary}\r\nContent-Disposition: form-data; name=\"images\"; filename=\"a.jpg\"\r\n"
               f"Content-Type: image/jpeg\r\n\r\n").encode() + jpeg(textured(3)) + bytes(4 * 2**20) \
        + f"\r\n--{boundary}--\r\n".encode()
    for headers, status in (({}, 401), ({"Authorization": "Bearer wrong"}, 401)):
        req = urllib.request.Request(server["url"] + "/api/images", data=payload, method="POST", headers={
            "Content-Type": f"multipart/form-data; boundary={boundary}", **headers})
        with pytest.raises(urllib.error.HTTPError) as e:
            urllib.request.urlopen(req, timeout=60)
        assert e.value.code == status and "error" in json.loads(e.value.read())


def test_the_page_in_headless_chromium(server, ukb56d, tmp_path):
    """Must show: a UKBench image chosen on the page fills the top results with its own group."""
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    assert chromium, "the browser test needs Chromium: apt-get install -y chromium"
    from playwright.sync_api import sync_playwright

    query = ukb56d["images"][21]  # group 5: images 20-23
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=chromium)
        page = browser.new_page(viewport={"width": 1280, "height": 900})
        problems = []
        page.on("pageerror", lambda e: problems.append(str(e)))
        page.goto(server["url"] + "/")
        page.wait_for_function("document.getElementById('figures').textContent.includes('images')")
        page.set_input_files("input[type=file][name=image]", str(query))
        page.wait_for_selector("[data-result-id]", timeout=60_000)
        cards = page.query_selector_all("[data-result-id]")
        ids = [int(c.get_attribute("data-result-id")) for c in cards]
        assert sorted(ids[:4]) == [20, 21, 22, 23], ids
        scores = [float(c.get_attribute("data-score")) for c in cards]
        assert all(c.query_selector("img") for c in cards)
        verified = [i for i, c in zip(ids, cards, strict=True) if c.get_attribute("data-verified") == "true"]
        assert set(verified) <= {20, 21, 22, 23} and 21 in verified
        assert scores[0] == pytest.approx(1.0, abs=1e-4)
        page.wait_for_function("[...document.querySelectorAll('[data-result-id] img')]"
                               ".every(i => i.complete)")
        page.screenshot(path=str(tmp_path / "page.png"), full_page=True)
        cards[1].click()  # the pair, inliers drawn
        page.wait_for_function("document.getElementById('pair-caption').textContent.includes('inliers')")
        # an upload through the form, with the key
        new = tmp_path / "new.jpg"
        new.write_bytes(jpeg(textured(77)))
        page.keyboard.press("Escape")
        page.fill("#key", KEY)
        page.set_input_files("#uploads", str(new))
        page.click("#upload-fields button")
        page.wait_for_function("/added|error|wrong|read-only/.test("
                               "document.getElementById('upload-status').textContent)")
        assert "added 1" in page.inner_text("#upload-status"), page.inner_text("#upload-status")
        # results show the file name, the whole path on hover
        page.keyboard.press("Escape")
        first = page.query_selector("[data-result-id] .path")
        assert first.inner_text() == query.name and first.get_attribute("title").endswith(str(query))
        # the API's own pages, with every request outside this server refused (no network)
        offline = browser.new_page()
        outside = []

        def only_local(route):
            if route.request.url.startswith(server["url"]):
                route.continue_()
            else:
                outside.append(route.request.url)
                route.abort()

        offline.route("**/*", only_local)
        offline.goto(server["url"] + "/docs")
        offline.wait_for_selector(".opblock-summary-path", timeout=30_000)
        shown = {e.inner_text() for e in offline.query_selector_all(".opblock-summary-path")}
        assert {"/api/query", "/api/images", "/api/images/{image_id}/thumbnail"} <= shown, shown
        assert not outside, outside
        browser.close()
    assert not problems, problems
    assert (tmp_path / "page.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert state(server["db"])[0] == len(ukb56d["images"]) + 37 + 1


def test_every_query_option_of_the_cli_is_a_parameter(small, image_dir):
    """``/api/query`` takes ``vocabtree query``'s options by the same names and rules: affine
    views, the score, stop words, the embedding, the inlier thresholds, expansion; a value out of
    its rule is a one-line 400."""
    data = (image_dir / "scene2_b.jpg").read_bytes()
    for params in ({"affine_views": 4}, {"score": "l2", "stop_words": 5, "embed_top": 0},
                   {"embed_weight": 0.5, "min_inliers": 20, "min_inliers_fundamental": 30, "expand": 0}):
        r = post_image(small, data, top=3, **params)
        assert r.status_code == 200, (params, r.text)
        assert r.json()["results"][0]["path"].endswith(("scene2_a.jpg", "scene2_b.jpg")), params
    spec = small.get("/openapi.json").json()["paths"]["/api/query"]["post"]["parameters"]
    from vocabtree.cli.main import parser

    query_cli = next(a for a in parser()._actions if a.dest == "command").choices["query"]
    cli = {a.dest for a in query_cli._actions if a.option_strings} - {"help", "quiet", "verbose", "progress",
                                                                     "json", "dask", "sequence"}
    assert cli <= {p["name"] for p in spec}, cli - {p["name"] for p in spec}
    for params, word in (({"score": "nope"}, "score"), ({"affine_views": 99}, "affine_views"),
                         ({"min_inliers": 1}, "min_inliers")):
        r = post_image(small, data, **params)
        assert r.status_code == 400 and word in r.json()["error"] and "\n" not in r.json()["error"], r.text
