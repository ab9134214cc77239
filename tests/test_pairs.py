"""``vocabtree pairs`` (issue 13): every image's top-K other images as a pair list for hloc and
COLMAP: no self pair, no duplicate line, K lines an image with --directed, each pair once without."""

from __future__ import annotations

import shutil

from conftest import run


def read_pairs(path) -> list[tuple[str, str]]:
    return [tuple(line.split(" ")) for line in path.read_text().splitlines()]


def mates_found(pairs, ukb) -> float:
    """Share of the UKBench images' group mates (file index // 4) among their listed neighbours."""
    group = {str(p): int(p.stem[-5:]) // 4 for p in sorted(ukb.glob("*.jpg"))}
    found = sum(1 for a, b in pairs if a in group and group.get(b) == group[a])
    return found / (3 * len(group))


def test_directed_and_undirected_pair_lists(ukb56d, tmp_path):
    out = tmp_path / "directed.txt"
    run("pairs", ukb56d["db"], "--top", "3", "--directed", "-o", out)
    directed = read_pairs(out)
    names = {a for a, _ in directed}
    assert len(names) == 93 and len(directed) == 3 * 93
    assert all(a != b for a, b in directed) and len(set(directed)) == len(directed)
    assert mates_found(directed, ukb56d["ukb"]) >= 0.9
    out2 = tmp_path / "pairs.txt"
    run("pairs", ukb56d["db"], "--top", "3", "-o", out2)
    undirected = read_pairs(out2)
    keys = [frozenset(p) for p in undirected]
    assert len(set(keys)) == len(keys) and all(len(k) == 2 for k in keys)
    assert set(keys) == {frozenset(p) for p in directed}


def test_verified_pairs_keep_the_contract(ukb56d, tmp_path):
    out = tmp_path / "verified.txt"
    run("pairs", ukb56d["db"], "--top", "3", "--directed", "--verify", "-o", out)
    pairs = read_pairs(out)
    assert len(pairs) == 3 * 93 and all(a != b for a, b in pairs) and len(set(pairs)) == len(pairs)
    assert mates_found(pairs, ukb56d["ukb"]) >= 0.9


def test_small_databases_and_names_a_list_cannot_hold(ukb56d, tmp_path):
    db = tmp_path / "small"
    run("add", db, *ukb56d["images"][:3], "--vocab", ukb56d["vocab"])
    out = tmp_path / "small.txt"
    run("pairs", db, "--top", "5", "--directed", "-o", out)
    pairs = read_pairs(out)
    assert len(pairs) == 6 and {a for a, _ in pairs} == {str(p) for p in ukb56d["images"][:3]}
    spaced = tmp_path / "with space.jpg"
    shutil.copy(ukb56d["images"][5], spaced)
    run("add", db, spaced)
    bad = run("pairs", db, "-o", tmp_path / "bad.txt", ok=False)
    assert bad.returncode != 0 and "white space" in bad.stderr and len(bad.stderr.splitlines()) == 1
    assert not (tmp_path / "bad.txt").exists()
