"""Shared fixtures: the evaluation data beside the repository, and small synthetic images."""

from __future__ import annotations

import contextlib
import io
import logging
import os
import signal
import socket
import struct
import subprocess
import sys
import time
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest

DATA = Path(os.environ.get("VOCABTREE_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))


@pytest.fixture(scope="session", autouse=True)
def feature_cache(tmp_path_factory):
    """One feature cache for the run (``VOCABTREE_FEATURE_CACHE``, inherited by the CLI's
    processes, shared by pytest-xdist's workers): each image is extracted once per setting
    however many tests index or query it. It lives in the run's temporary folder, which a passing
    run removes (``tmp_path_retention_policy``), as Dask's scratch folders do."""
    from vocabtree import runtime
    from vocabtree.features.cache import ENV

    before = os.environ.get(ENV)
    base = tmp_path_factory.getbasetemp()
    # pytest-xdist's workers each have a base under the run's: they share the run's cache
    root = (base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base) / "feature-cache"
    root.mkdir(exist_ok=True)
    os.environ[ENV] = str(root)
    runtime.configure(feature_cache=root)  # this process's API calls; the CLI reads the variable
    # Dask's workers' scratch folders (local clusters and the ``dask worker`` processes) go there too
    dask_before = os.environ.get("DASK_TEMPORARY_DIRECTORY")
    os.environ["DASK_TEMPORARY_DIRECTORY"] = str(root.parent)
    yield Path(os.environ[ENV])
    runtime.configure(feature_cache=None)
    for name, value in ((ENV, before), ("DASK_TEMPORARY_DIRECTORY", dask_before)):
        if value is None:
            del os.environ[name]
        else:
            os.environ[name] = value


#: The reason of the skips for missing data (counted in the summary).
NO_DATA = "evaluation data not found at"


def data_required() -> bool:
    """Whether missing data fails the tests that need it: in CI (``CI`` set, as CI services and
    ``.ci/run`` set it, or ``VOCABTREE_REQUIRE_DATA=1``); elsewhere they skip, counted loudly."""
    return any(os.environ.get(k, "").lower() not in ("", "0", "false")
               for k in ("CI", "VOCABTREE_REQUIRE_DATA"))


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """``../shared/data`` (or ``VOCABTREE_DATA``): the tests that need it fail in CI without it,
    and skip elsewhere (the summary says how many, and why)."""
    if not (DATA / "ukbench56" / "images").is_dir():
        message = f"{NO_DATA} {DATA} (set VOCABTREE_DATA to the folder of ../shared/data)"
        if data_required():
            pytest.fail(message, pytrace=False)
        pytest.skip(message)
    return DATA


#: Fixtures that make a test slow: the real evaluation data, a real server process, a real cluster.
SLOW_FIXTURES = {"shared_data", "server", "scheduler"}


def pytest_collection_modifyitems(config, items):
    """The tiers: a test is ``slow`` when it needs the evaluation data or a real server process
    (directly or through its fixtures), or says so with ``@pytest.mark.slow`` (a Dask cluster, a
    second Python process per step); ``pytest -m "not slow"`` is the quick tier."""
    for item in items:
        if SLOW_FIXTURES & set(getattr(item, "fixturenames", ())):
            item.add_marker(pytest.mark.slow)


def pytest_terminal_summary(terminalreporter, exitstatus, config):
    """Say once, loudly, how many tests skipped for want of the evaluation data."""
    skipped = [r for r in terminalreporter.stats.get("skipped", [])
               if NO_DATA in str(getattr(r, "longrepr", ""))]
    if skipped:
        n = len(skipped)
        terminalreporter.write_line(
            f"{n} test{'s' if n != 1 else ''} skipped: the evaluation data is not at {DATA}; set "
            "VOCABTREE_DATA to ../shared/data's path to run them (under CI they fail instead)",
            red=True, bold=True)


def run(*args, ok=True, process=False) -> subprocess.CompletedProcess:
    """The real ``vocabtree`` command with ``args``; asserts success unless ``ok=False``.

    It runs in this process, through the console script's entry point (``vocabtree.cli.main``)
    with stdout and stderr captured, which saves a Python start (1.2 s here) per call; with
    ``process=True`` in a new process, for what only a process shows (exit on a closed pipe,
    what other libraries write to the stderr file descriptor, concurrent writers)."""
    argv = [str(a) for a in args]
    if process:
        out = subprocess.run([sys.executable, "-m", "vocabtree.cli", *argv],
                             capture_output=True, text=True, timeout=600)
    else:
        out = _in_process(argv)
    if ok:
        assert out.returncode == 0, out.stderr
    return out


def _in_process(argv: list[str]) -> subprocess.CompletedProcess:
    from vocabtree.cli import main

    stdout, stderr = io.StringIO(), io.StringIO()
    handlers = logging.getLogger().handlers[:]
    try:
        with contextlib.redirect_stdout(stdout), contextlib.redirect_stderr(stderr):
            try:
                status = main(argv)
            except SystemExit as e:  # argparse's usage errors and --help
                status = e.code if isinstance(e.code, int) else 0 if e.code is None else 2
    finally:
        logging.getLogger().handlers[:] = handlers
    return subprocess.CompletedProcess(["vocabtree", *argv], status, stdout.getvalue(), stderr.getvalue())


def writing(db) -> bool:
    """Whether another process holds ``db``'s writer lock (a plain database, or a shard)."""
    from vocabtree import Busy, Database

    try:
        Database.open(db, writable=True, wait=0).close()
    except Busy:
        return True
    return False


def wait_until(event, timeout: float = 120.0) -> bool:
    """Poll ``event()`` until it is true (an event to wait for, not a count in a time window);
    False when ``timeout`` seconds pass first."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if event():
            return True
        time.sleep(0.02)
    return False


def kill_after(proc: subprocess.Popen, seconds: float) -> None:
    """``kill -9`` of ``proc`` after ``seconds`` (reaped: nothing is left running)."""
    time.sleep(seconds)
    proc.send_signal(signal.SIGKILL)
    proc.wait()


def free_port() -> int:
    """A TCP port free on 127.0.0.1 (for servers and schedulers the tests start)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def textured(seed: int = 0, size: tuple[int, int] = (480, 640)) -> np.ndarray:
    """A random 8-bit BGR image with blobs and edges that detectors find features on."""
    rng = np.random.default_rng(seed)
    img = np.full((*size, 3), 128, np.uint8)
    for _ in range(120):
        c = tuple(int(v) for v in rng.integers(0, 256, 3))
        x, y = int(rng.integers(0, size[1])), int(rng.integers(0, size[0]))
        if rng.random() < 0.5:
            cv2.circle(img, (x, y), int(rng.integers(4, 40)), c, -1)
        else:
            w, h = int(rng.integers(8, 80)), int(rng.integers(8, 80))
            cv2.rectangle(img, (x, y), (x + w, y + h), c, -1)
    return cv2.GaussianBlur(img, (3, 3), 0)


def png_header_only(w: int, h: int) -> bytes:
    """A small PNG whose header announces ``w`` x ``h`` pixels (a decompression bomb's shape)."""
    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    ihdr = struct.pack(">IIBBBBB", w, h, 8, 0, 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\0" * 64))
            + chunk(b"IEND", b""))


@pytest.fixture(scope="session")
def image_dir(tmp_path_factory) -> Path:
    """Eight synthetic textured JPEGs: four scenes, each also as a rotated, brighter view."""
    d = tmp_path_factory.mktemp("images")
    for s in range(4):
        img = textured(s)
        cv2.imwrite(str(d / f"scene{s}_a.jpg"), img)
        m = cv2.getRotationMatrix2D((320, 240), 12, 0.9)
        view = cv2.warpAffine(img, m, (640, 480), borderMode=cv2.BORDER_REFLECT)
        cv2.imwrite(str(d / f"scene{s}_b.jpg"), cv2.convertScaleAbs(view, alpha=1.1, beta=10))
    return d


ROUTE_FRAMES = 50  # frames per traversal of the synthetic route


@pytest.fixture(scope="session")
def route(tmp_path_factory):
    """Two traversals of one long textured wall: frames are 320x240 crops 40 px apart; the
    second traversal is brighter and noisier. Written as JPEGs a_00..a_49, b_00..b_49."""
    d = tmp_path_factory.mktemp("route")
    wall = cv2.cvtColor(textured(7, (240, 320 + 40 * ROUTE_FRAMES)), cv2.COLOR_BGR2GRAY)
    rng = np.random.default_rng(0)
    for k in range(ROUTE_FRAMES):
        crop = wall[:, 40 * k: 40 * k + 320]
        cv2.imwrite(str(d / f"a_{k:02d}.jpg"), crop)
        second = np.clip(crop * 1.15 + 12 + rng.normal(0, 4, crop.shape), 0, 255).astype(np.uint8)
        cv2.imwrite(str(d / f"b_{k:02d}.jpg"), second)
    return d


@pytest.fixture(scope="session")
def vocab(image_dir, tmp_path_factory) -> Path:
    """A small SIFT vocabulary (8 x 3) of the synthetic images, saved to a file. Its databases
    extract 400 features at 400 px (a quarter of the default work: these tests are about
    behaviour, the figures are measured at the defaults elsewhere)."""
    from vocabtree import FeatureConfig, TreeConfig, Vocabulary

    voc = Vocabulary.train(sorted(image_dir.glob("*.jpg")), TreeConfig(branching=8, depth=3),
                           feature=FeatureConfig(max_features=400, max_side=400, min_side=400))
    path = tmp_path_factory.mktemp("voc") / "v.vtv"
    voc.save(path)
    return path


@pytest.fixture(scope="session")
def ukb56d(shared_data, tmp_path_factory) -> dict:
    """The ukb56+d protocol built once through the real CLI: a depth-4 vocabulary (seed 0) of the
    56 UKBench images and the 37 distractors, and a database of them. Tests that change the
    database work on a copy."""
    tmp = tmp_path_factory.mktemp("ukb56d")
    ukb, dis = shared_data / "ukbench56" / "images", shared_data / "distractors"
    run("train", ukb, dis, "-o", tmp / "v.vtv", "--depth", "4", "--seed", "0")
    run("add", tmp / "db", ukb, dis, "--vocab", tmp / "v.vtv")
    return {"vocab": tmp / "v.vtv", "db": tmp / "db", "ukb": ukb, "distractors": dis,
            "images": sorted(ukb.glob("*.jpg"))}


def dask_worker(address: str, nanny: bool = True) -> subprocess.Popen:
    """A real ``dask worker --nthreads 1`` of the scheduler at ``address``, on 127.0.0.1 (without
    a nanny, a killed worker stays dead: a lost node)."""
    bin_dir = sys.executable.rsplit("/", 1)[0]
    return subprocess.Popen([f"{bin_dir}/dask", "worker", address, "--nthreads", "1", "--no-dashboard",
                             "--host", "127.0.0.1", *([] if nanny else ["--no-nanny"])],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def dask_scheduler(port: int) -> subprocess.Popen:
    """A real ``dask scheduler`` on 127.0.0.1:``port``, once it accepts connections."""
    bin_dir = sys.executable.rsplit("/", 1)[0]
    proc = subprocess.Popen([f"{bin_dir}/dask", "scheduler", "--host", "127.0.0.1", "--port", str(port),
                             "--no-dashboard"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        try:
            socket.create_connection(("127.0.0.1", port), timeout=1).close()
            break
        except OSError:
            time.sleep(0.2)
    return proc


def dask_cluster(workers: int, nanny: bool = True) -> tuple[str, list[subprocess.Popen]]:
    """A real ``dask scheduler`` on 127.0.0.1 with ``workers`` workers (:func:`dask_worker`), once
    they have all joined: its address, and the processes (the scheduler first)."""
    port = free_port()
    address = f"tcp://127.0.0.1:{port}"
    procs = [dask_scheduler(port)]
    procs += [dask_worker(address, nanny) for _ in range(workers)]
    from dask.distributed import Client

    if workers:
        with Client(address, timeout=60) as c:
            c.wait_for_workers(workers, timeout=60)
    return address, procs


def stop_cluster(address: str, procs: list[subprocess.Popen]) -> None:
    """Shut the scheduler down (it stops its workers) and reap every process."""
    from dask.distributed import Client

    try:
        with Client(address, timeout=30) as c:
            c.shutdown()
    except OSError:
        pass  # the scheduler is gone already
    for p in procs:
        try:
            p.wait(timeout=30)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


@pytest.fixture(scope="session")
def scheduler():
    """A real ``dask scheduler`` and two ``dask worker --nthreads 1`` on 127.0.0.1."""
    address, procs = dask_cluster(2)
    yield address
    stop_cluster(address, procs)


#: The command in a new process (for what only a process shows: a closed pipe, another
#: library's writes to the stderr file descriptor, signals).
CLI = [sys.executable, "-m", "vocabtree.cli"]


def images(image_dir) -> list[str]:
    """The synthetic images' paths, sorted."""
    return sorted(str(p) for p in image_dir.glob("*.jpg"))


def debris(folder) -> list[str]:
    """What an interrupted writer left in ``folder``: hidden or ``.part`` files."""
    return [p.name for p in folder.iterdir() if p.name.startswith(".") or p.name.endswith(".part")]


def one_line_error(out, status=2) -> str:
    """The error line of a refused command (one line, the right status, no traceback)."""
    lines = out.stderr.strip().splitlines()
    assert out.returncode == status, out.stderr
    assert len(lines) == 1 and lines[0].startswith("vocabtree: error: "), out.stderr
    return lines[0]


@pytest.fixture(scope="session")
def graf_vocab(shared_data, tmp_path_factory):
    """A small vocabulary of the graf sequence, and the sequence."""
    from vocabtree import TreeConfig, Vocabulary

    seq = shared_data / "graf"
    path = tmp_path_factory.mktemp("graf") / "graf.vtv"
    Vocabulary.train(sorted(str(p) for p in seq.glob("img*.ppm")), TreeConfig(depth=3)).save(path)
    return path, seq
