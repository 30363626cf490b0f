"""Images of any size/aspect -> model input, and the pixel mapping back."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from PIL import Image

from xstreamvggt import images
from xstreamvggt.preprocess import preprocess_image

from conftest import SHARED


def _marker_image(h: int, w: int, centre: tuple[float, float], radius: float = 6.0) -> np.ndarray:
    """A grey image with a black disc at `centre` (u, v) (white padding then weighs nothing)."""
    v, u = np.mgrid[0:h, 0:w]
    img = np.full((h, w, 3), 0.6, dtype=np.float32)
    img[(u - centre[0]) ** 2 + (v - centre[1]) ** 2 <= radius ** 2] = 0.0
    return img


def _centroid(chw: torch.Tensor) -> np.ndarray:
    a = chw[0].numpy()
    wgt = np.clip(0.6 - a, 0, None)
    v, u = np.mgrid[0:a.shape[0], 0:a.shape[1]]
    return np.array([(u * wgt).sum() / wgt.sum(), (v * wgt).sum() / wgt.sum()])


@pytest.mark.parametrize("h,w", [(384, 512), (512, 384), (300, 300), (1000, 200), (50, 70)])
def test_crop_mode_sizes_like_the_official_loader(h, w):
    x, m = preprocess_image(np.zeros((h, w, 3), np.uint8), mode="crop")
    new_h = int(round(h * 518 / w / 14)) * 14
    assert x.shape == (3, min(new_h, 518), 518)
    assert x.dtype == torch.float32
    assert m.model_size == tuple(x.shape[1:]) and m.orig_size == (h, w)


@pytest.mark.parametrize("h,w", [(384, 512), (512, 384), (1000, 200)])
def test_pad_mode_is_square_and_white_padded(h, w):
    x, m = preprocess_image(np.zeros((h, w, 3), np.uint8), mode="pad")
    assert x.shape == (3, 518, 518)
    # content is black, padding white; both present unless square
    assert x.min().item() == 0.0 and x.max().item() == 1.0
    assert torch.all(x[:, 0, 0] == 1.0) and torch.all(x[:, 259, 259] == 0.0)


@pytest.mark.parametrize("path", ["8-bit", "float"])
@pytest.mark.parametrize("mode", ["crop", "pad"])
@pytest.mark.parametrize("h,w,centre", [(384, 512, (130.0, 200.0)), (900, 400, (300.0, 450.0)),
                                        (200, 700, (500.0, 60.0))])
def test_mapping_follows_a_marker(mode, h, w, centre, path):
    img = _marker_image(h, w, centre, radius=max(h, w) / 40)
    if path == "8-bit":
        img = np.rint(img * 255).astype(np.uint8)
    else:
        img[img > 0] += 1e-4  # not an 8-bit level: the float path
        assert images.rgb_array(img).dtype == np.float32
    x, m = preprocess_image(img, mode=mode)
    found = _centroid(x)
    np.testing.assert_allclose(m.to_model(centre), found, atol=0.6)
    np.testing.assert_allclose(m.to_original(found), centre, atol=0.6 / min(m.scale_x, m.scale_y))


def test_round_trip_points_and_intrinsics():
    _, m = preprocess_image(np.zeros((900, 400, 3), np.uint8), target=224, mode="crop")
    pts = np.random.default_rng(0).uniform(0, 400, size=(10, 2))
    np.testing.assert_allclose(m.to_original(m.to_model(pts)), pts, atol=1e-9)
    k_model = np.array([[300.0, 0, 112.0], [0, 290.0, 112.0], [0, 0, 1]])
    k_orig = m.intrinsic_to_original(k_model)
    np.testing.assert_allclose(m.intrinsic_to_model(k_orig), k_model, atol=1e-9)
    # projecting a 3D point with the original intrinsics, then mapping, equals the model projection
    X = np.array([0.3, -0.2, 2.0])
    uv_o = (k_orig @ X)[:2] / X[2]
    uv_m = (k_model @ X)[:2] / X[2]
    np.testing.assert_allclose(m.to_model(uv_o), uv_m, atol=1e-9)


def test_input_types_agree():
    rng = np.random.default_rng(1)
    u8 = rng.integers(0, 256, size=(60, 80, 3), dtype=np.uint8)
    a, _ = preprocess_image(u8, target=112)
    b, _ = preprocess_image(Image.fromarray(u8), target=112)
    c, _ = preprocess_image(u8.astype(np.float32) / 255, target=112)
    d, _ = preprocess_image(torch.from_numpy(u8).permute(2, 0, 1).float() / 255, target=112)
    assert torch.equal(a, b) and torch.equal(a, c) and torch.equal(a, d)
    assert 0.0 <= a.min() and a.max() <= 1.0


def test_rgba_is_composited_on_white_and_grey_is_replicated():
    rgba = np.zeros((28, 28, 4), np.uint8)  # fully transparent
    x, _ = preprocess_image(rgba, target=28)
    assert torch.all(x == 1.0)
    g, _ = preprocess_image(np.full((28, 28), 0.5, np.float32), target=28)
    assert g.shape == (3, 28, 28) and torch.allclose(g, torch.full_like(g, 0.5))
    g1, _ = preprocess_image(np.full((28, 28, 1), 0.5, np.float32), target=28)
    assert torch.equal(g1, g)


def test_bad_inputs_raise_clear_errors():
    with pytest.raises(ValueError, match="mode"):
        preprocess_image(np.zeros((10, 10, 3), np.uint8), mode="stretch")
    with pytest.raises(ValueError, match="multiple of 14"):
        preprocess_image(np.zeros((10, 10, 3), np.uint8), target=500)
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        preprocess_image(np.full((10, 10, 3), 2.0, np.float32))
    with pytest.raises(ValueError, match="RGB"):
        preprocess_image(np.zeros((10, 10, 5), np.uint8))
    with pytest.raises(ValueError, match="dtype"):
        preprocess_image(np.zeros((10, 10, 3), np.int64))


def test_sixteen_bit_and_other_pil_modes_keep_their_range(tmp_path):
    import io

    grey16 = np.linspace(0, 65535, 28 * 42).reshape(28, 42).astype(np.uint16)
    buf = io.BytesIO()
    Image.fromarray(grey16).save(buf, format="PNG")  # 16-bit grey PNG (Pillow reads I;16 or I)
    buf.seek(0)
    png16 = Image.open(buf)
    want = torch.from_numpy(grey16 / 65535.0).float().expand(3, -1, -1)
    for img in (png16, grey16, np.repeat(grey16[..., None], 3, axis=2), Image.fromarray(grey16.astype(np.int32))):
        x, _ = preprocess_image(img, target=42)
        assert x.shape == (3, 28, 42)
        assert torch.allclose(x, want, atol=1e-6), type(img)
    x, _ = preprocess_image(Image.fromarray(np.full((28, 42), 0.25, np.float32)), target=42)  # mode F
    assert torch.allclose(x, torch.full_like(x, 0.25))
    # Only RGBA is composited onto white (as the official loader does); palette + alpha and grey + alpha
    # lose their alpha in convert("RGB"): a transparent PA image shows its palette colour, black.
    for img in (Image.new("PA", (42, 28)), Image.new("LA", (42, 28), (0, 0))):
        x, _ = preprocess_image(img, target=42)
        assert torch.all(x == 0.0), img.mode
    x, _ = preprocess_image(Image.new("RGBA", (42, 28), (0, 0, 0, 0)), target=42)  # transparent RGBA: white
    assert torch.all(x == 1.0)
    x, _ = preprocess_image(torch.full((3, 28, 42), 51, dtype=torch.uint8), target=42)  # uint8 tensor
    assert torch.allclose(x, torch.full_like(x, 0.2))
    with pytest.raises(ValueError, match=r"\[0, 65535\]"):
        preprocess_image(Image.fromarray(np.full((28, 42), 70000, np.int32)))


def test_tall_crop_resizes_only_the_kept_rows():

    rng = np.random.default_rng(0)
    img = rng.random((777, 301, 3)).astype(np.float32)
    x, m = preprocess_image(img, target=140)
    new_h = int(round(777 * 140 / 301 / 14)) * 14
    full = images._resize_float(img, new_h, 140)  # resize everything, then centre-crop: the official order
    top = (new_h - 140) // 2
    np.testing.assert_allclose(x.numpy().transpose(1, 2, 0), full[top:top + 140], atol=1e-5)
    # a 1-pixel-wide strip 100000 rows tall: the full resize would be 518 x 51.8M x 3 floats (322 GB)
    x, m = preprocess_image(np.zeros((100_000, 1, 3), np.uint8))
    assert x.shape == (3, 518, 518) and m.orig_size == (100_000, 1)


# ---------------------------------------------------------------- the official loader, bit for bit

OFFICIAL = SHARED / "reference" / "preprocess"


def _official_cases() -> list[dict]:
    index = OFFICIAL / "index.json"
    return json.loads(index.read_text()) if index.exists() else []


@pytest.fixture(scope="module")
def official() -> dict[str, np.ndarray]:
    if not (OFFICIAL / "official_loader.npz").exists():
        pytest.skip("../shared/reference/preprocess is not here")
    with np.load(OFFICIAL / "official_loader.npz") as data:
        return {k: data[k] for k in data.files}


def test_every_official_key_is_covered(official):
    assert sorted(c["key"] for c in _official_cases()) == sorted(official) and len(official) == 14


@pytest.mark.parametrize("case", _official_cases(), ids=lambda c: c["key"])
def test_8bit_files_are_bit_identical_to_the_official_loader(case, official):
    want = official[case["key"]]
    path = SHARED / case["input"]
    assert list(want.shape) == case["shape"]
    # the file as every path reads it (reconstruct, the client), a PIL image, and its uint8 array
    x, m = preprocess_image(images.read_image_file(path), mode=case["mode"])
    assert x.dtype == torch.float32 and tuple(x.shape) == want.shape
    assert np.abs(x.numpy() - want).max() == 0.0
    y, _ = preprocess_image(Image.open(path), mode=case["mode"])
    assert np.abs(y.numpy() - want).max() == 0.0
    assert m.model_size == want.shape[1:]


def test_float_8bit_levels_take_the_8bit_path_and_other_floats_the_float_path():
    rng = np.random.default_rng(3)
    u8 = rng.integers(0, 256, size=(37, 53, 3), dtype=np.uint8)
    a, _ = preprocess_image(u8, target=140)
    b, _ = preprocess_image(u8.astype(np.float32) / 255, target=140)
    assert torch.equal(a, b)
    assert torch.equal(a * 255, torch.round(a * 255))  # 8-bit levels only
    # 16-bit and other float input keep their precision: no rounding to 8-bit levels
    u16 = np.clip(u8.astype(np.int64) * 257 + rng.integers(-100, 100, size=u8.shape), 0, 65535).astype(np.uint16)
    c, _ = preprocess_image(u16, target=140)
    off_levels = (c * 255 - torch.round(c * 255)).abs()
    assert off_levels.max() > 0.1
    # float resize of the same picture stays close to the 8-bit one (differences are PIL's 8-bit rounding)
    assert (c - a).abs().max() < 24 / 255  # (random noise: PIL clips the overshoot of each 8-bit pass)


def test_8bit_path_differs_from_a_float_resize():
    """The reason for the 8-bit path: resizing in float gives other values than the official loader."""
    rng = np.random.default_rng(4)
    u8 = rng.integers(0, 256, size=(64, 80, 3), dtype=np.uint8)
    eight, _ = images.to_model_input(u8, target=112)
    flt = images._resize_float(u8.astype(np.float32) / 255, 84, 112)
    assert np.abs(eight - flt).max() > 1 / 255


def test_tall_8bit_crop_without_the_full_intermediate_is_within_one_level(monkeypatch):
    rng = np.random.default_rng(5)
    u8 = rng.integers(0, 256, size=(900, 384, 3), dtype=np.uint8)
    exact, _ = images.to_model_input(u8, mode="crop")
    monkeypatch.setattr(images, "_FULL_RESIZE_MAX_PIXELS", 0)
    banded, _ = images.to_model_input(u8, mode="crop")
    assert banded.shape == exact.shape == (518, 518, 3)
    assert np.abs(banded - exact).max() <= 1 / 255 + 1e-7


def test_size_rule_is_one_function():
    for h, w in [(384, 512), (512, 384), (900, 384), (37, 53), (3, 4), (100_000, 1)]:
        for mode in ("crop", "pad"):
            x, m = preprocess_image(np.zeros((h, w, 3), np.uint8), mode=mode)
            assert tuple(x.shape[1:]) == images.model_input_size(h, w, mode, 518) == m.model_size
    assert images.model_input_size(3, 4, "crop") == (392, 518)  # the default session size for 4:3 frames
    assert images.model_input_size(42, 56, "none") == (42, 56)
    assert images.model_input_size(300, 400, "crop", 224, patch_size=16) == (160, 224)  # round(10.5) = 10
    assert images.model_input_size(310, 400, "crop", 224, patch_size=16) == (176, 224)
    with pytest.raises(ValueError, match="multiple of 16"):
        images.model_input_size(300, 400, "crop", 518, patch_size=16)
    from xstreamvggt.config import ModelConfig

    assert images.PATCH_SIZE == ModelConfig().patch_size


def test_image_module_is_torch_free():
    import subprocess
    import sys

    # the readers and the 8-bit resize a robot needs to stream (client/sinks still use torch for poses)
    code = ("import sys, xstreamvggt.images, xstreamvggt_client.sources; "
            "assert 'torch' not in sys.modules, 'torch was imported'")
    subprocess.run([sys.executable, "-c", code], check=True)


def test_none_mode_keeps_the_size_and_refuses_sides_off_the_patch_grid():
    img = np.zeros((50, 60, 3), np.uint8)
    with pytest.raises(ValueError, match=r"mode 'none' keeps the image's size.*multiples of the patch size 14; "
                                         r"got 50x60 \(height x width\).*'crop' or 'pad'"):
        preprocess_image(img, mode="none")
    with pytest.raises(ValueError, match="patch size 14"):
        images.model_input_size(50, 60, "none")
    t, mapping = preprocess_image(np.zeros((42, 56, 3), np.uint8), mode="none")
    assert tuple(t.shape) == (3, 42, 56) and mapping.model_size == (42, 56)


def test_unknown_mode_lists_every_mode():
    for call in (lambda: preprocess_image(np.zeros((10, 10, 3), np.uint8), mode="stretch"),
                 lambda: images.resize_geometry(10, 10, "stretch")):
        with pytest.raises(ValueError, match=r"^unknown preprocess mode 'stretch'; choose one of crop, pad, none$"):
            call()


def test_step_refuses_a_frame_off_the_patch_grid_naming_the_patch_size(model):
    from xstreamvggt.cache import CacheConfig
    from xstreamvggt.session import StreamingSession

    s = StreamingSession(model, CacheConfig("full", kv_bits=16))
    try:
        with pytest.raises(ValueError, match=r"50x60 .*multiple of 14"):
            s.step(torch.zeros(3, 50, 60))
    finally:
        s.close()


def test_an_npz_without_frames_says_so(tmp_path):
    path = tmp_path / "empty.npz"
    np.savez(path, images=np.zeros((0, 3, 28, 42), np.float32))
    with pytest.raises(images.ImageReadError, match=r"'images' holds no frames \(shape \[0, 3, 28, 42\]\)"):
        images.read_npz_images(path)


def test_an_all_nan_npz_is_refused_without_a_numpy_warning(tmp_path):
    import warnings

    path = tmp_path / "nan.npz"
    np.savez(path, images=np.full((2, 3, 28, 42), np.nan, np.float32))
    half = tmp_path / "half.npz"
    frames = np.full((2, 3, 28, 42), 0.5, np.float32)
    frames[0, 0, 0, 0] = np.nan
    np.savez(half, images=frames)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # numpy's "All-NaN slice encountered" was printed before the error
        with pytest.raises(images.ImageReadError, match=r"finite and lie in \[0, 1\] \(got only NaN or inf\)"):
            images.read_npz_images(path)
        with pytest.raises(images.ImageReadError, match=r"\(got \[0.5, 0.5\], and NaN or inf\)"):
            images.read_npz_images(half)


def test_a_pil_image_given_to_step_is_refused_with_a_hint_and_no_torch_warning(model):
    import warnings

    from PIL import Image

    from xstreamvggt.cache import CacheConfig
    from xstreamvggt.session import StreamingSession

    s = StreamingSession(model, CacheConfig("full", kv_bits=16))
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # torch's "non-writable NumPy array" warning came first
            with pytest.raises(ValueError, match=r"got shape \[28, 42, 3\]: an \[H, W, 3\] image.*preprocess_image"):
                s.step(Image.new("RGB", (42, 28)))
    finally:
        s.close()
