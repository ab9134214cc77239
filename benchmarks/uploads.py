"""Parallel uploads to ``vocabtree serve`` at its default ``--write-wait``, on 127.0.0.1 only.

N clients each upload one new image at the same moment (landmarks photos, then distractors),
while ``vocabtree add`` adds images from another process. Reports every answer's status, how long
each upload held the writer lock (the service's ``timing_ms.locked``) against its extraction
(``timing_ms.extract``, outside any lock), whether the outside ``add`` succeeded, and that every
upload is listed once.

    python benchmarks/uploads.py [--data ../shared/data] [--uploads 16] [--json OUT.json]

The server serves a database of the ukb56+d images (depth 4, seed 0) built first; the feature cache
is switched off for every process.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx
from serve import ENV, KEY, start_server, vocabtree

from vocabtree import runtime
from vocabtree.features import list_images
from vocabtree.versions import versions


async def upload_all(url: str, paths: list) -> list[httpx.Response]:
    async with httpx.AsyncClient(timeout=300) as client:
        return await asyncio.gather(*(client.post(
            f"{url}/api/images", headers={"Authorization": f"Bearer {KEY}"},
            files=[("images", (Path(p).name, Path(p).read_bytes()))]) for p in paths))


def main() -> None:
    runtime.configure()  # as the CLI does: OpenMP's idle threads asleep, FFmpeg quiet
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", default=str(Path(__file__).resolve().parents[2] / "shared" / "data"))
    p.add_argument("--uploads", type=int, default=16)
    p.add_argument("--json", help="also write the figures to this file")
    args = p.parse_args()
    data = Path(args.data)
    photos = sorted((data / "landmarks" / "images").rglob("*.jpg"))
    photos = (photos + list_images([data / "distractors"]))[: args.uploads]
    outside = sorted(map(Path, list_images([data / "corridor" / "ref"])))[:4]
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        ukb = str(data / "ukbench56" / "images")
        vocabtree("train", ukb, "-o", str(tmp / "v.vtv"), "--depth", "4", "--seed", "0")
        vocabtree("add", str(tmp / "db"), ukb, "--vocab", str(tmp / "v.vtv"))
        (tmp / "key").write_text(KEY + "\n")
        proc, url = start_server(tmp / "db", tmp / "key")
        try:
            cli = subprocess.Popen([sys.executable, "-m", "vocabtree.cli", "--no-progress", "add",
                                    str(tmp / "db"), *map(str, outside)], env=ENV, stdout=subprocess.PIPE,
                                   stderr=subprocess.PIPE, text=True)
            t0 = time.perf_counter()
            answers = asyncio.run(upload_all(url, photos))
            wall = time.perf_counter() - t0
            cli_out, cli_err = cli.communicate(timeout=300)
            listing = httpx.get(f"{url}/api/images", params={"limit": 1000}, timeout=60).json()
        finally:
            proc.terminate()
            proc.wait(timeout=30)
    ok = [r.json() for r in answers if r.status_code == 200]
    locked = [a["timing_ms"]["locked"] for a in ok]
    extract = [a["timing_ms"]["extract"] for a in ok]
    paths = [row["path"] for row in listing["images"]]
    figures = {
        "uploads": len(photos), "status": sorted(r.status_code for r in answers),
        "wall_s": round(wall, 2),
        "locked_ms_median": round(statistics.median(locked), 1) if locked else None,
        "locked_ms_max": round(max(locked), 1) if locked else None,
        "extract_ms_median": round(statistics.median(extract), 1) if extract else None,
        "outside_add_exit": cli.returncode, "outside_add": (cli_out + cli_err).strip(),
        "every_upload_listed_once": all(paths.count(Path(p).name) == 1 for p in photos),
        "images_after": listing["total"],
        "versions": versions(),
    }
    print(json.dumps(figures, indent=2))
    if args.json:
        Path(args.json).write_text(json.dumps(figures, indent=2) + "\n")


if __name__ == "__main__":
    main()
