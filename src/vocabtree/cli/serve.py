"""``vocabtree serve``: the HTTP API and web page over a database, on uvicorn (extra ``[serve]``)."""

from __future__ import annotations

import argparse
import ipaddress
import os
import socket
from pathlib import Path

from ..config import ServeConfig
from ..errors import Error, ParameterError, describe
from ..storage.store import kind_of, not_a
from .options import dask_option, option
from .render import plural

#: The environment variable that may hold the API key (``--api-key-file`` wins).
KEY_ENV = "VOCABTREE_API_KEY"


def register(sub, common) -> None:
    p = sub.add_parser("serve", parents=[common], help="serve a database over HTTP: JSON API and web page")
    p.add_argument("db", metavar="DB", help="database directory (plain or sharded)")
    option(p, "--host", ServeConfig, "host", "address to listen on")
    option(p, "--port", ServeConfig, "port", "port to listen on (0: any free port)")
    p.add_argument("--api-key-file", metavar="F", help="file holding the key that writes need "
                   f"(Authorization: Bearer KEY); else env {KEY_ENV}; none: read-only (default none)")
    option(p, "--max-upload-mb", ServeConfig, "max_upload_mb", "largest request body", metavar="MB")
    option(p, "--write-wait", ServeConfig, "write_wait", "seconds a write waits for the writer lock "
           "before answering 503", metavar="SECONDS")
    option(p, "--workers", ServeConfig, "workers", "queries computed at once; none: one per core",
           type=int, metavar="N")
    dask_option(p, "hold the shards (each opened once by an actor on a worker) and answer there")
    option(p, "--replicas", ServeConfig, "replicas", "with --dask: actors held of each shard, on distinct "
           "workers while there are enough (a lost one fails over to another)", metavar="R")
    p.set_defaults(run=run)


def api_key(args: argparse.Namespace) -> str | None:
    """The key from ``--api-key-file`` (first line) or the environment, or None."""
    if args.api_key_file:
        try:
            lines = Path(args.api_key_file).read_text().strip().splitlines()
        except OSError as e:
            raise Error(describe(args.api_key_file, f"cannot read the API key ({e.strerror or e})")) from None
        if not lines or not lines[0].strip():
            raise ParameterError(describe(args.api_key_file, "empty API key file"))
        return lines[0].strip()
    return os.environ.get(KEY_ENV, "").strip() or None


def _loopback(host: str) -> bool:
    try:
        return all(ipaddress.ip_address(a[4][0]).is_loopback
                   for a in socket.getaddrinfo(host, None))
    except (OSError, ValueError):
        return False


def run(args: argparse.Namespace) -> int:
    if args.replicas != 1 and not args.dask:
        raise ParameterError(f"--replicas {args.replicas}: replicas are actors on a Dask cluster (--dask)")
    if kind_of(args.db) not in ("database", "sharded"):
        raise Error(not_a(args.db, "database"))
    try:
        import uvicorn

        from ..serve import Service, create_app
    except ImportError as e:
        raise Error(f"serve needs the [serve] extra ({e.name} is missing): pip install 'vocabtree[serve]'") \
            from None
    config = ServeConfig(host=args.host, port=args.port, max_upload_mb=args.max_upload_mb,
                         write_wait=args.write_wait, workers=args.workers, replicas=args.replicas)
    key = api_key(args)
    service = Service(args.db, config, key, dask=args.dask)
    out = args.out
    if key is None:
        out.info("no API key (--api-key-file or env VOCABTREE_API_KEY): read-only, writes get 403")
        if not _loopback(config.host):
            out.warning(f"listening on {config.host} without an API key: anyone who reaches it can query")
    try:
        sock = socket.create_server((config.host, config.port))
    except OSError as e:
        service.close()
        raise Error(f"cannot listen on {config.host}:{config.port} ({e.strerror or e})") from None
    host, port = sock.getsockname()[:2]
    shards = f" in {service.db.n_shards} shards" if kind_of(args.db) == "sharded" else ""
    where = f" held on the Dask cluster {args.dask}" if args.dask else ""
    out.info(f"{args.db}: {plural(len(service.db), 'image')}{shards}{where}; "
             f"serving on http://{host}:{port}/ "
             f"(API at /docs){'' if key is None else ', writes with the API key'}")
    level = "info" if args.verbose else "warning"
    server = uvicorn.Server(uvicorn.Config(create_app(service), log_level=level))
    try:
        server.run(sockets=[sock])
    finally:
        sock.close()
        service.close()
    return 0
