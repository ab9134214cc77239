"""The house rules, checked on the source: defaults written once (the CLI's equal config.py's), no
private names imported across modules, no function over 60 lines outside the numba kernels, and
imports that only point down the layers."""

from __future__ import annotations

import ast
import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from vocabtree import config
from vocabtree.cli import loops as loops_cli
from vocabtree.cli.main import parser
from vocabtree.config import (
    AddConfig,
    FeatureConfig,
    IndexConfig,
    LoopConfig,
    QueryConfig,
    TreeConfig,
    VerifyConfig,
    default,
)
from vocabtree.index import SCORES

SRC = Path(__file__).resolve().parents[1] / "src" / "vocabtree"
#: Layers, lowest first: a module may import from its own layer's lower entries and from below.
LAYERS = [
    {"errors"},
    {"config"},
    {"kernels", "progress", "versions"},
    {"features", "storage", "index"},
    {"runtime"},
    {"vocab", "verify"},
    {"search"},
    {"database"},
    {"sharding"},
    {"distributed"},
    {"layouts"},
    {"viz"},
    {"loops", "eval", "demo", "serve", "io"},
    {"cli"},
]
RANK = {name: i for i, layer in enumerate(LAYERS) for name in layer}
#: Within a layer, which room may use which (features before vocab and verify; vocab and features
#: use storage).
SAME_LAYER_OK = {("vocab", "features"), ("features", "storage"), ("vocab", "storage"), ("verify", "features"),
                 ("eval", "loops")}


def modules():
    for path in sorted(SRC.rglob("*.py")):
        yield path, ast.parse(path.read_text())


def room(path: Path) -> str:
    rel = path.relative_to(SRC)
    return rel.parts[0].removesuffix(".py")


def imported_rooms(path: Path, tree: ast.AST):
    """(line, room) of every import of another vocabtree room by ``path``."""
    depth = len(path.relative_to(SRC).parts) - 1  # 0 for top-level modules
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.level:
            up = node.level - 1  # levels above the module's own package
            if up < depth:
                continue  # inside the module's own subpackage
            if node.module:
                yield node.lineno, node.module.split(".")[0]
            else:
                for alias in node.names:
                    yield node.lineno, alias.name
        elif isinstance(node, ast.ImportFrom) and (node.module or "").startswith("vocabtree."):
            yield node.lineno, node.module.split(".")[1]


def test_every_room_has_a_layer():
    assert {room(p) for p, _ in modules()} - {"__init__", "__main__"} <= set(RANK)


def test_imports_point_down():
    wrong = []
    for path, tree in modules():
        me = room(path)
        if me in ("__init__", "__main__"):
            continue
        for line, other in imported_rooms(path, tree):
            if other == "__version__" or other == me:
                continue
            ok = RANK[other] < RANK[me] or (me, other) in SAME_LAYER_OK
            if not ok:
                wrong.append(f"{path.relative_to(SRC)}:{line} imports {other}")
    assert wrong == []


def test_no_private_name_is_imported_from_another_module():
    found = [f"{p.relative_to(SRC)}:{n.lineno} {a.name}" for p, tree in modules() for n in ast.walk(tree)
             if isinstance(n, ast.ImportFrom) for a in n.names
             if a.name.startswith("_") and not a.name.endswith("__")]
    assert found == []


def test_no_module_over_500_lines_and_no_class_over_200():
    """Small modules with one job each: a longer one is split by domain, as kernels/ and config/
    are, a longer class by role, as Vocabulary and its TreeArrays are."""
    long = [f"{p.relative_to(SRC)} ({len(p.read_text().splitlines())} lines)" for p, _ in modules()
            if len(p.read_text().splitlines()) > 500]
    big = [f"{p.relative_to(SRC)}:{n.lineno} {n.name} ({n.end_lineno - n.lineno + 1} lines)"
           for p, tree in modules() for n in ast.walk(tree)
           if isinstance(n, ast.ClassDef) and n.end_lineno - n.lineno + 1 > 200]
    assert long == [] and big == []


def _jitted(fn: ast.FunctionDef | ast.AsyncFunctionDef) -> bool:
    return any("njit" in ast.unparse(d) for d in fn.decorator_list)


def test_no_function_over_60_lines_outside_the_kernels():
    long = [f"{p.relative_to(SRC)}:{n.lineno} {n.name} ({n.end_lineno - n.lineno + 1} lines)"
            for p, tree in modules() if "kernels" not in p.parts for n in ast.walk(tree)
            if isinstance(n, ast.FunctionDef | ast.AsyncFunctionDef) and n.end_lineno - n.lineno >= 60
            and not _jitted(n)]
    assert long == []


# every CLI option that has a config field: (argv, dest, class, field)
CLI_DEFAULTS = [
    (["train", "x", "-o", "v"], "feature", FeatureConfig, "kind"),
    (["train", "x", "-o", "v"], "max_features", FeatureConfig, "max_features"),
    (["train", "x", "-o", "v"], "branching", TreeConfig, "branching"),
    (["train", "x", "-o", "v"], "depth", TreeConfig, "depth"),
    (["train", "x", "-o", "v"], "seed", TreeConfig, "seed"),
    (["train", "x", "-o", "v"], "sample", TreeConfig, "sample"),
    (["train", "x", "-o", "v"], "max_iter", TreeConfig, "max_iter"),
    (["add", "db", "x"], "batch_size", AddConfig, "batch_size"),
    (["query", "db", "x"], "top", QueryConfig, "top"),
    (["query", "db", "x"], "score", QueryConfig, "score"),
    (["query", "db", "x"], "stop_words", QueryConfig, "stop_words"),
    (["query", "db", "x"], "verify_top", QueryConfig, "verify_top"),
    (["query", "db", "x"], "min_inliers", VerifyConfig, "min_inliers"),
    (["query", "db", "x"], "min_inliers_fundamental", VerifyConfig, "min_inliers_fundamental"),
    (["show", "db", "x", "-o", "o.png"], "verify_top", QueryConfig, "verify_top"),
    (["loops", "s"], "train_frames", LoopConfig, "train_frames"),
    (["loops", "s"], "every", LoopConfig, "every"),
    (["loops", "s"], "sequence", LoopConfig, "sequence"),
    (["loops", "s"], "min_score", LoopConfig, "min_score"),
    (["loops", "s"], "min_ratio", LoopConfig, "min_ratio"),
    (["loops", "s"], "consistency", LoopConfig, "consistency"),
    (["evaluate", "vpr", "--ref", "r", "--query", "q", "--gt", "g"], "depth", TreeConfig, "depth"),
    (["evaluate", "vpr", "--ref", "r", "--query", "q", "--gt", "g"], "score", IndexConfig, "score"),
    (["evaluate", "vpr", "--ref", "r", "--query", "q", "--gt", "g"], "score_levels", IndexConfig,
     "score_levels"),
    (["evaluate", "vpr", "--ref", "r", "--query", "q", "--gt", "g"], "beam", IndexConfig, "beam"),
    (["evaluate", "vpr", "--ref", "r", "--query", "q", "--gt", "g"], "verify_top", QueryConfig, "verify_top"),
    (["demo"], "seed", TreeConfig, "seed"),
]


@pytest.mark.parametrize(("argv", "dest", "cls", "name"), CLI_DEFAULTS)
def test_cli_defaults_are_the_config_defaults(argv, dest, cls, name):
    args = parser().parse_args(argv)
    assert getattr(args, dest) == default(cls, name)


def test_add_settings_fixed_at_creation_default_to_none_and_say_the_config_default(capsys):
    """A database keeps its own settings: `add` passes only what was given (none: IndexConfig's)."""
    args = parser().parse_args(["add", "db", "x"])
    assert [args.weighting, args.score, args.score_levels, args.beam] == [None] * 4
    with pytest.raises(SystemExit):
        parser().parse_args(["add", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    for name in ("weighting", "score", "score_levels", "beam"):
        assert f"(default {default(IndexConfig, name)})" in text


def test_loop_cli_defaults_that_are_not_plain_values(capsys):
    args = parser().parse_args(["loops", "s"])
    assert [args.feature, args.seed] == [None, None]  # given only without --vocab
    with pytest.raises(SystemExit):
        parser().parse_args(["loops", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert f"(default {default(FeatureConfig, 'kind')})" in text
    assert f"(default {default(TreeConfig, 'seed')})" in text
    d = LoopConfig()
    assert int(args.exclude_recent) == d.exclude_recent
    assert args.velocities == d.velocities
    # no --min-inliers: the detector picks LOOP_VERIFY or, for binary features, LOOP_VERIFY_BINARY
    assert args.min_inliers is None and d.verify is None
    assert loops_cli._config(args).verify is None
    given = loops_cli._config(parser().parse_args(["loops", "s", "--min-inliers", "9"])).verify
    assert (given.min_inliers, given.min_inliers_fundamental) == (9, 9)


def test_every_help_states_the_default():
    p = parser()
    sub = next(a for a in p._actions if a.dest == "command")  # argparse keeps subparsers here
    missing = []
    for name, sp in sub.choices.items():
        subs = [a for a in sp._actions if a.dest == "layout"]
        parsers = list(subs[0].choices.values()) if subs else [sp]
        for q in parsers:
            for a in q._actions:
                shows = a.default in (None, False, []) or "default" in (a.help or "")
                if a.option_strings and a.dest != "help" and not shows:
                    missing.append(f"{name} {a.option_strings[0]}")
    assert missing == []


def test_names_of_scores_and_weightings_agree():
    assert tuple(SCORES) == config.SCORES
    with pytest.raises(config.ParameterError, match="unknown weighting"):
        IndexConfig(weighting="bm25")


def _members(protocol: type) -> set[str]:
    """The names a protocol declares, its bases' protocols included (attributes and methods)."""
    out: set[str] = set()
    for cls in protocol.__mro__:
        if cls is object or not getattr(cls, "_is_protocol", False) or cls.__name__ == "Protocol":
            continue
        out |= {n for n in vars(cls) if not n.startswith("_") or n in ("__len__", "__enter__", "__exit__")}
        out |= set(getattr(cls, "__annotations__", {}))
    return out - {"__annotations__", "__abstractmethods__", "__dict__", "__weakref__", "__parameters__"}


def test_every_layout_and_proxy_has_every_member_its_role_names():
    """The roles are checked, not trusted: a shard (a database, an actor's proxy) has every member
    of :class:`Shard`, an index (a database, a sharded one) every member of :class:`Index`."""
    from vocabtree import Database, ShardedDatabase
    from vocabtree.database import Index, Shard
    from vocabtree.distributed.actors import ActorShard

    def missing(cls, protocol):
        return sorted(m for m in _members(protocol) if not hasattr(cls, m)
                      and m not in getattr(cls, "__annotations__", {}) and m not in ("vocabulary", "config"))

    assert _members(Shard) >= {"scores", "verify", "writer", "refresh", "query_words", "whole"}
    for cls in (Database, ActorShard):
        assert missing(cls, Shard) == [], cls
    for cls in (Database, ShardedDatabase):
        assert missing(cls, Index) == [], cls



def test_the_database_is_composed_of_parts_that_inherit_nothing():
    """``Database`` holds its parts instead of inheriting them: no part derives from another,
    each is given only the parts it uses, and the façade's forwarded calls reach the part's own
    method (same docstring) on the instance's parts."""
    import inspect

    from vocabtree import Database, Vocabulary
    from vocabtree.database.catalogue import Catalogue
    from vocabtree.database.core import Core
    from vocabtree.database.stored import StoredFeatures
    from vocabtree.database.update import VocabularyUpdate
    from vocabtree.database.writes import Writer

    parts = {"core": Core, "catalogue": Catalogue, "stored": StoredFeatures, "writes": Writer,
             "updater": VocabularyUpdate}
    assert Database.__bases__ == (object,) and all(c.__bases__ == (object,) for c in parts.values())
    given = {name: list(inspect.signature(c.__init__).parameters)[1:] for name, c in parts.items()}
    assert given["catalogue"] == ["core"] and given["writes"] == ["core", "stored"]
    assert "updater" not in sum(given.values(), [])  # nothing depends on the vocabulary update
    rng = np.random.default_rng(0)
    voc = Vocabulary.train([rng.integers(0, 256, (400, 128)).astype(np.float32)], branching=4, depth=2,
                           show_progress=False)
    db = Database.memory(voc)
    for name, cls in parts.items():
        assert isinstance(getattr(db, name), cls)
    assert Database.rows.__doc__ == Catalogue.rows.__doc__ and db.rows() == db.catalogue.rows() == []
    assert Database.verify.__doc__ == StoredFeatures.verify.__doc__ and len(db) == len(db.core) == 0
def _numbers(value: object) -> list[float]:
    """Every number inside a JSON value (nested lists and dicts included)."""
    if isinstance(value, bool) or value is None or isinstance(value, str):
        return []
    if isinstance(value, int | float):
        return [float(value)]
    items = value.values() if isinstance(value, dict) else value
    return [x for v in items for x in _numbers(v)]  # type: ignore[union-attr]


def test_every_readme_figure_is_a_recorded_one_with_its_command():
    """The README's performance table is read from docs/benchmarks.json: each row's protocol is a
    recorded one, its command recorded it, and every number in its vocabtree and peer cells is
    one of that protocol's recorded figures, to the digits shown."""
    root = Path(__file__).resolve().parents[1]
    readme = (root / "README.md").read_text()
    table = readme.split("| protocol | vocabtree | peers, same data | how |")[1].split("\n\n")[0]
    rows = [[c.strip() for c in line.strip().strip("|").split(" | ")] for line in table.splitlines()[2:]]
    record = json.loads((root / "docs" / "benchmarks.json").read_text())
    protocols = sorted({r["protocol"] for r in record}, key=len, reverse=True)
    assert len(rows) >= 10
    for what, ours, peers, how in rows:
        protocol = next((p for p in protocols if what.lower().startswith(p.lower())), None)
        assert protocol, f"no recorded protocol for: {what}"
        recorded = [r for r in record if r["protocol"] == protocol]
        command = how.strip("`")
        assert any(r.get("command", "").startswith(command) for r in recorded), (what, command)
        values = [v for r in recorded for v in _numbers({k: v for k, v in r.items() if k != "settings"})]
        for token in re.findall(r"(?<![\w.])\d+(?:\.\d+)?", ours + " " + peers):  # not p95's 95
            digits = len(token.split(".")[1]) if "." in token else 0
            assert any(f"{v:.{digits}f}" == token for v in values), (what, token)


@pytest.mark.slow  # two pytest runs
def test_missing_data_fails_under_ci_and_is_counted_loudly_otherwise(tmp_path):
    """The data fixture: skipped (and counted in the summary) locally, a failure in CI."""
    test = "tests/test_cli.py::test_ukb56_protocol_ns_score"
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    # the inner runs are not xdist workers, and keep their temporary folders inside this test's
    env = {k: v for k, v in os.environ.items()
           if k not in ("CI", "VOCABTREE_REQUIRE_DATA") and not k.startswith("PYTEST_XDIST")}
    env["VOCABTREE_DATA"] = str(tmp_path / "nowhere")
    inner = [sys.executable, "-m", "pytest", "-p", "no:cacheprovider", "-n0", "-q", test]
    local = subprocess.run([*inner, "--basetemp", str(tmp_path / "local")],
                           cwd=root, env=env, capture_output=True, text=True, timeout=300)
    assert local.returncode == 0 and "1 test skipped: the evaluation data is not at" in local.stdout
    ci = subprocess.run([*inner, "--basetemp", str(tmp_path / "ci")],
                        cwd=root, env={**env, "CI": "true"}, capture_output=True, text=True, timeout=300)
    assert ci.returncode == 1 and "evaluation data not found" in ci.stdout, ci.stdout
    shutil.rmtree(tmp_path, ignore_errors=True)
