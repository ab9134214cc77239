"""Decoding every supported format and refusing hostile files with a one-line reason."""

from __future__ import annotations

import struct
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import png_header_only, textured

import vocabtree as vt
from vocabtree import FeatureConfig, ImageError, extract
from vocabtree.features import decode, extract_gray, extract_many, extractor, list_images


def encode(img, ext, params=()):
    ok, buf = cv2.imencode(ext, img, list(params))
    assert ok
    return buf.tobytes()


@pytest.mark.parametrize("ext", [".jpg", ".png", ".ppm", ".bmp", ".tiff", ".webp"])
def test_decodes_formats(ext):
    img = textured(1)
    gray = decode(encode(img, ext))
    assert gray.shape == (480, 640) and gray.dtype == np.uint8


@pytest.mark.parametrize("params", [(), (cv2.IMWRITE_JPEG_QUALITY, 40), (cv2.IMWRITE_JPEG_PROGRESSIVE, 1),
                                    (cv2.IMWRITE_JPEG_SAMPLING_FACTOR, cv2.IMWRITE_JPEG_SAMPLING_FACTOR_444)])
def test_jpegs_decode_to_opencvs_own_pixels(params):
    for img in (textured(3), cv2.cvtColor(textured(4), cv2.COLOR_BGR2GRAY)):
        data = encode(img, ".jpg", params)
        reference = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
        if reference.ndim == 3:
            reference = cv2.cvtColor(reference, cv2.COLOR_BGR2GRAY)
        assert np.array_equal(decode(data), reference)


def test_a_damaged_jpeg_decodes_with_a_warning_naming_it(caplog):
    data = bytearray(encode(textured(5), ".jpg"))
    rng = np.random.default_rng(0)
    for pos in rng.integers(len(data) // 4, len(data) - 100, 6):
        data[pos] ^= 1 << int(rng.integers(0, 8))
    with caplog.at_level("WARNING"):
        gray = decode(bytes(data), "flipped.jpg")
    assert gray.shape == (480, 640)
    assert "flipped.jpg: damaged JPEG data, decoded as far as it goes (libjpeg: " in caplog.text
    caplog.clear()
    with caplog.at_level("WARNING"):
        decode(encode(textured(5), ".jpg"), "clean.jpg")
    assert caplog.text == ""


def test_decodes_16bit_gray_rgba():
    img = textured(2)
    g16 = (cv2.cvtColor(img, cv2.COLOR_BGR2GRAY).astype(np.uint16) * 64)  # 14-bit range
    for data in (encode(g16, ".png"), encode(g16, ".pgm"), encode(g16, ".tiff")):
        gray = decode(data)
        assert gray.dtype == np.uint8 and gray.max() == 255  # stretched, not darkened
    rgba = cv2.cvtColor(img, cv2.COLOR_BGR2BGRA)
    assert decode(encode(rgba, ".png")).shape == (480, 640)
    assert len(extract(encode(g16, ".png"))) > 100


@pytest.mark.parametrize(
    ("data", "reason"),
    [
        (b"", "empty file"),
        (b"this is not an image at all" * 10, "not an image"),
        (png_header_only(30000, 30000), "image too large"),
    ],
)
def test_hostile_bytes(data, reason):
    with pytest.raises(ImageError, match=reason) as e:
        decode(data, "evil.png")
    assert str(e.value).startswith("evil.png: ") and "\n" not in str(e.value)


def test_truncated_files():
    jpg = encode(textured(3), ".jpg")
    png = encode(textured(3), ".png")
    for data in (jpg[: len(jpg) // 2], png[: len(png) // 2]):
        with pytest.raises(ImageError, match="truncated"):
            decode(data, "cut")


def test_tiny_and_featureless_images(tmp_path):
    one = tmp_path / "one.png"
    cv2.imwrite(str(one), np.zeros((1, 1), np.uint8))
    with pytest.raises(ImageError, match="one.png: no features found"):
        extract(one)
    flat = encode(np.full((200, 200), 90, np.uint8), ".png")
    with pytest.raises(ImageError, match="no features"):
        extract(flat)
    with pytest.raises(ImageError, match="file not found"):
        extract(tmp_path / "missing.jpg")
    with pytest.raises(ImageError, match="is a directory"):
        extract(tmp_path)


def test_tiny_frames_are_upscaled_and_coordinates_stay_original():
    small = cv2.resize(textured(4), (160, 120), interpolation=cv2.INTER_AREA)
    f = extract(encode(small, ".png"))
    assert f.width == 160 and f.height == 120 and len(f) > 100
    assert f.xy[:, 0].max() < 160 and f.xy[:, 1].max() < 120 and f.xy.min() > -1
    big = cv2.resize(textured(4), (2560, 1920))
    f = extract(encode(big, ".jpg"), FeatureConfig(max_side=1024))
    assert f.width == 2560 and f.xy[:, 0].max() > 1500


def test_weak_texture_lowers_threshold():
    rng = np.random.default_rng(0)
    faint = (128 + rng.normal(0, 10, (480, 640))).clip(0, 255).astype(np.uint8)
    faint = cv2.GaussianBlur(faint, (5, 5), 0)
    cfg = FeatureConfig(kind="orb")
    f = extract_gray(faint, cfg)
    first = cv2.ORB_create(nfeatures=1000, fastThreshold=20).detect(faint, None)
    assert len(f) > len(first)


@pytest.mark.parametrize("kind", ["sift", "rootsift", "orb", "brisk", "akaze"])
def test_every_feature_kind(kind):
    f = extract(encode(textured(5), ".png"), FeatureConfig(kind=kind, max_features=300))
    assert 0 < len(f) <= 300
    assert f.descriptors.dtype == (np.uint8 if kind in ("orb", "brisk", "akaze") else np.float32)
    assert f.xy.shape == (len(f), 2) and f.size.shape == f.angle.shape == (len(f),)
    if kind == "rootsift":
        np.testing.assert_allclose(np.linalg.norm(f.descriptors, axis=1), 1, atol=1e-3)


def test_extract_many_keeps_order_and_reports_errors(tmp_path):
    good = encode(textured(6), ".png")
    out = list(extract_many([good, b"", good], FeatureConfig(max_features=100)))
    assert [isinstance(r, ImageError) for _, r in out] == [False, True, False]
    assert out[0][1].sha256 == out[2][1].sha256


def test_list_images_expands_folders_and_lists_read_from_their_own_folder(tmp_path):
    (tmp_path / "sub").mkdir()
    for name in ("b.jpg", "a.PNG", "notes.txt", "sub/c.webp"):
        (tmp_path / name).write_bytes(b"x")
    (tmp_path / "lists").mkdir()
    lst = tmp_path / "lists" / "list.txt"
    lst.write_text(f"one.jpg\n# comment\n\n../two.png\n{tmp_path / 'b.jpg'}\n")
    got = list_images([str(tmp_path), "@" + str(lst)])
    assert got == [str(tmp_path / "a.PNG"), str(tmp_path / "b.jpg"), str(tmp_path / "sub" / "c.webp"),
                   str(tmp_path / "lists" / "one.jpg"), str(tmp_path / "lists" / "../two.png"),
                   str(tmp_path / "b.jpg")]


def test_folder_scan_skips_the_databases_inside_it(tmp_path):
    (tmp_path / "a.jpg").write_bytes(b"x")
    for db, marker in (("index.vtdb", "vocabtree.json"), ("sharded.vtdb", "shards.json")):
        (tmp_path / db / "thumbnails").mkdir(parents=True)
        (tmp_path / db / marker).write_text("{}")
        (tmp_path / db / "thumbnails" / "0-256.jpg").write_bytes(b"x")
    (tmp_path / "plain").mkdir()
    (tmp_path / "plain" / "b.jpg").write_bytes(b"x")
    assert list_images([tmp_path]) == [str(tmp_path / "a.jpg"), str(tmp_path / "plain" / "b.jpg")]


@pytest.mark.parametrize("kind", ["sift", "orb"])
def test_threshold_ladder_and_its_start(kind):
    ladder = extractor(kind).thresholds

    flat = cv2.GaussianBlur(cv2.cvtColor(textured(3), cv2.COLOR_BGR2GRAY), (9, 9), 4)
    cfg = FeatureConfig(kind=kind, max_features=2000)  # more than a blurred image gives
    f = extract_gray(flat, cfg)
    assert f.threshold == ladder[-1]  # the ladder went all the way down
    again = extract_gray(flat, cfg, start=f.threshold)  # one pass at the floor: the same result
    np.testing.assert_array_equal(again.xy, f.xy)
    few = FeatureConfig(kind=kind, max_features=300)  # the first threshold finds that many
    rich = extract_gray(cv2.cvtColor(textured(4), cv2.COLOR_BGR2GRAY), few)
    assert rich.threshold == ladder[0]
    low = extract_gray(cv2.cvtColor(textured(4), cv2.COLOR_BGR2GRAY), few, start=ladder[1])
    assert low.threshold == ladder[1] and len(low) == len(rich)


def test_sift_from_octave_0_finds_the_same_places_in_original_pixels():
    """first_octave=0 detects on the image halved (OpenCV doubles it back, exactly): the
    keypoints it shares with OpenCV's own doubled scale space lie where those do, in original
    pixels, and it keeps none of the finest scales."""
    img = cv2.cvtColor(textured(5), cv2.COLOR_BGR2GRAY)
    full = extract_gray(img, FeatureConfig())
    fast = extract_gray(img, FeatureConfig(first_octave=0))
    assert len(fast) > 200 and fast.width == 640 and fast.height == 480
    assert fast.size.min() > np.percentile(full.size, 10)  # the doubled octave's small blobs are gone
    matches = cv2.BFMatcher(cv2.NORM_L2, crossCheck=True).match(fast.descriptors, full.descriptors)
    close = [m for m in matches if m.distance < 80]
    assert len(close) > 100
    gap = np.array([fast.xy[m.queryIdx] - full.xy[m.trainIdx] for m in close])
    # OpenCV's own doubling puts every keypoint a quarter pixel down and right; the exact one does not
    assert np.abs(np.median(gap, axis=0) + 0.25).max() < 0.15


def test_first_octave_is_checked_and_older_vocabularies_read_as_octave_minus_1():
    from vocabtree import ParameterError

    with pytest.raises(ParameterError, match="first_octave applies to SIFT kinds only"):
        FeatureConfig(kind="orb", first_octave=0)
    old = {k: v for k, v in FeatureConfig().to_dict().items() if k != "first_octave"}
    assert FeatureConfig.stored(old).first_octave == -1  # what every earlier vocabulary used
    assert FeatureConfig.stored(old).identity() == old  # so their digests stay what they were
    assert FeatureConfig(first_octave=0).identity()["first_octave"] == 0


def test_a_folder_of_frames_is_listed_with_the_numbers_in_names_by_value(tmp_path):
    from vocabtree.features import list_images

    for name in ("1800.png", "180.png", "10430.png", "frame_9.png", "frame_10.png", "a007.png", "a06.png"):
        (tmp_path / name).write_bytes(b"")
    names = [Path(p).name for p in list_images([tmp_path])]
    assert names == ["180.png", "1800.png", "10430.png", "a06.png", "a007.png", "frame_9.png", "frame_10.png"]


def test_a_feature_cache_returns_exactly_what_extraction_returns(image_dir, tmp_path, monkeypatch):
    """The suite's time goes to SIFT; its session-wide feature cache must change no result."""
    from vocabtree.features import cache

    gray = vt.features.decode((image_dir / "scene1_a.jpg").read_bytes())
    cfg = vt.FeatureConfig(max_features=300)
    monkeypatch.setattr(cache, "_directory", None)  # restored after the test: the session's cache
    fresh = vt.features.extract_gray(gray, cfg)
    vt.runtime.configure(feature_cache=tmp_path / "c")
    first, second = vt.features.extract_gray(gray, cfg), vt.features.extract_gray(gray, cfg)
    files = list((tmp_path / "c").rglob("*.npz"))
    assert len(files) == 1
    for f in (first, second):
        for k in ("xy", "size", "angle", "descriptors"):
            np.testing.assert_array_equal(getattr(f, k), getattr(fresh, k))
            assert getattr(f, k).dtype == getattr(fresh, k).dtype
        assert (f.width, f.height, f.threshold) == (fresh.width, fresh.height, fresh.threshold)
    # other settings, another ladder start or other pixels are other entries
    keys = {cache.cache_key(gray, cfg, None), cache.cache_key(gray, vt.FeatureConfig(), None),
            cache.cache_key(gray, cfg, 0.01), cache.cache_key(gray[:, ::-1].copy(), cfg, None)}
    assert len(keys) == 4
    files[0].write_bytes(b"damaged")  # a damaged entry is a miss, and is written anew
    again = vt.features.extract_gray(gray, cfg)
    np.testing.assert_array_equal(again.descriptors, fresh.descriptors)
    assert files[0].stat().st_size > 1000


def _chunk(kind: bytes, data: bytes, crc: int | None = None) -> bytes:
    crc = zlib.crc32(kind + data) if crc is None else crc
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", crc)


def test_a_damaged_ancillary_png_chunk_is_dropped_as_libpng_does():
    img = textured(4)
    png = cv2.imencode(".png", img)[1].tobytes()
    want = decode(png)
    for kind, data in ((b"iCCP", b"icc\x00\x00" + zlib.compress(b"\x01" * 64)), (b"tEXt", b"a\x00b")):
        broken = png[:33] + _chunk(kind, data, crc=0xDEADBEEF) + png[33:]
        assert np.array_equal(decode(broken, "profile.png"), want)
    idat = png.index(b"IDAT") - 4  # a damaged critical chunk is still refused
    (length,) = struct.unpack(">I", png[idat: idat + 4])
    end = idat + 12 + length
    bad = png[:end - 4] + b"\x00\x00\x00\x00" + png[end:]
    with pytest.raises(vt.ImageError, match="profile.png"):
        decode(bad, "profile.png")


def test_demo_photos_are_read_without_libpng_chatter(tmp_path, capfd):
    from vocabtree.demo import make_views

    db_paths, queries = make_views(tmp_path, 0)
    assert len(queries) == 2 * len(db_paths)
    assert cv2.imread(db_paths[0]).ndim == 3  # colour kept
    assert "libpng" not in capfd.readouterr().err


@pytest.mark.parametrize("contrast, step", [(0.2, 0.005), (0.3, 0.01)])
def test_the_sift_ladder_read_off_one_pass_at_its_floor_finds_what_each_step_finds(contrast, step,
                                                                                    monkeypatch):
    """A frame short of features at the first contrast step is detected once more at the floor,
    and the step that suffices is read off the responses: the threshold that trying 0.01 and then
    0.005 gives, and its features (as a set): all of them at the floor; at 0.01 all but the few
    that OpenCV's floor pass starts from a fainter pixel (its pre-threshold is half the step's)."""
    from vocabtree.features import cache, extractors

    monkeypatch.setattr(cache, "_directory", None)  # extraction itself, not the session's cache
    noise = cv2.GaussianBlur(np.random.default_rng(0).integers(0, 256, (120, 160), dtype=np.uint8),
                             (0, 0), 1.2)
    faint = np.clip((noise.astype(np.float32) - 128) * contrast + 128, 0, 255).astype(np.uint8)
    cfg = FeatureConfig(max_features=300)
    got = extract_gray(faint, cfg)
    sift = extractor("sift")
    work, _ = extractors.work_image(faint, cfg)
    for t in sift.thresholds:  # the ladder written out: each step a pass of its own
        _, kps, desc, _ = extractors._detect(work, cfg, sift, t)
        if len(kps) >= cfg.max_features:
            break
    assert got.threshold == t == step and len(got) == len(kps) == cfg.max_features
    rows = set(map(tuple, np.column_stack([got.angle, got.descriptors]).tolist()))
    want = set(map(tuple, np.column_stack([[k.angle for k in kps], desc]).tolist()))
    assert rows == want if step == sift.thresholds[-1] else len(rows & want) >= 0.98 * len(want)
