"""``vocabtree pairs``: every image's top-K other images as a pair list for hloc and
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


def test_pairs_rank_as_query_does(ukb56d, shared_data, tmp_path):
    """Through the one pipeline: an image's neighbours are what ``query`` answers for its file,
    the embedding, verification, re-ranking and expansion included, less the image itself. On a
    store that keeps the descriptors (``--keypoints full``): unverified, the same lists for all
    93 images; verified, the same verified neighbours for all and the same lists for all but
    what the stored keypoints' float16 sizes and angles move among the candidates that match by
    chance (1 of 93: a third and a fourth chance inlier). A compact store verifies a stored
    image by its match codes, a query file by its descriptors: the same verified neighbours for
    87 of 93 images there (docs/interop.md)."""
    import vocabtree as vt
    from vocabtree.config import PairsConfig, QueryConfig
    from vocabtree.io.pairs import pair_results

    run("add", tmp_path / "full", shared_data / "ukbench56" / "images", shared_data / "distractors",
        "--vocab", ukb56d["vocab"], "--keypoints", "full")
    with vt.Database.open(tmp_path / "full") as db:
        ids = {r["path"]: r["id"] for r in db.rows()}
        for verify in (False, True):
            cfg = QueryConfig(verify=verify)
            got: dict[int, list[tuple[int, bool]]] = {}
            for a, b, v in pair_results(db, PairsConfig(top=5, directed=True, query=cfg)):
                got.setdefault(a, []).append((b, v is not None and v.verified))
            same = 0
            for path, me in ids.items():
                hits = [h for h in db.query(path, cfg, top=6) if h.id != me][:5]
                expected = [(h.id, h.verification is not None and h.verification.verified) for h in hits]
                assert [i for i, ok in got[me] if ok] == [i for i, ok in expected if ok], path
                same += got[me] == expected
            assert same == len(ids) if not verify else same >= 0.95 * len(ids), (verify, same)
