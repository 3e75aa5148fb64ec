"""Image preprocessing shared by the pipeline and serving (X-VLA `datasets/dataset.py`; docs/xvla.md), with PIL.

Resize to `size x size` bicubic (aspect not kept), then in training ColorJitter(brightness=0.2,
contrast=0.2, saturation=0.2, hue=0) per view with torchvision's semantics (factors ~ U[0.8, 1.2], the three
ops in a random order, PIL ImageEnhance = torchvision's PIL path). Outputs stay uint8 HWC RGB; ImageNet
normalization happens on device in the model.

Speed (bit-identical to ImageEnhance): brightness and contrast blend every pixel with a *constant* (0, resp. the
rounded mean of the "L" image), so their result is a per-value function: a 256-entry table computed by
`Image.blend` itself on a 256-pixel ramp, applied with `Image.point`. Saturation blends with the pixel's own gray
value, which no per-value table covers, and stays `ImageEnhance.Color`. 8-bit RGB PNGs (`_png_rgb8`): inflated in
one call by ISA-L (`isal`), then unfiltered by PIL's own PNG decoder: the same pixels as `Image.open` at about half
the cost; anything else takes `Image.open`.
"""

from __future__ import annotations

import io
import struct
import zlib

import numpy as np
from PIL import Image, ImageEnhance

try:  # ISA-L inflate: ~2x zlib on PNG data (optional: without it PIL inflates)
    from isal.isal_zlib import decompress as _inflate
    from isal.isal_zlib import error as _InflateError
except ImportError:  # pragma: no cover - isal is a declared dependency
    _inflate, _InflateError = None, zlib.error

JITTER = (0.2, 0.2, 0.2)  # brightness, contrast, saturation (hue 0)


def _to_pil(img: np.ndarray | Image.Image, where: str = "image") -> Image.Image:
    if isinstance(img, Image.Image):
        return img.convert("RGB") if img.mode != "RGB" else img
    a = np.asarray(img)
    if a.dtype != np.uint8 or a.ndim != 3 or a.shape[-1] != 3:
        raise ValueError(f"{where}: expected uint8 [h, w, 3] RGB, got {a.dtype} {a.shape}")
    return Image.fromarray(a)


_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _png_rgb8(data: bytes) -> Image.Image | None:
    """8-bit RGB non-interlaced PNG (what datasets hold) -> RGB image via PIL's own PNG ("zip") pixel decoder.

    Same decoder and pixels as `Image.open`, minus its per-chunk Python machinery; None for any other PNG
    (palette, alpha, gray, 16-bit, interlaced, malformed chunk layout) so the caller falls back to PIL.
    """
    if not data.startswith(_PNG_SIGNATURE) or len(data) < 33 or data[8:16] != b"\x00\x00\x00\rIHDR":
        return None
    w, h, depth, color, _, _, interlace = struct.unpack_from(">IIBBBBB", data, 16)
    if depth != 8 or color != 2 or interlace != 0 or w * h > (Image.MAX_IMAGE_PIXELS or w * h):
        return None
    if zlib.crc32(data[12:29]) != struct.unpack_from(">I", data, 29)[0]:
        return None  # PIL reports the broken header
    view, idat, pos, n = memoryview(data), [], 33, len(data)
    while pos + 8 <= n:
        length, kind = struct.unpack_from(">I4s", data, pos)
        if pos + 12 + length > n:
            return None
        if kind == b"IDAT":
            idat.append(view[pos + 8 : pos + 8 + length])
        elif kind == b"IEND":
            break
        elif kind[:1].isupper():
            return None  # a critical chunk other than IDAT/IEND (PLTE, a second IHDR, ...): let PIL judge
        pos += 12 + length
    else:
        return None
    if not idat:
        return None
    stream = b"".join(idat)
    if _inflate is not None:
        # PIL's decoder inflates row by row (~1 ms for a 224 px view, nearly all of its time); inflate in one
        # call with ISA-L, then hand PIL the same filtered rows as *stored* deflate blocks: it only unfilters.
        try:
            rows = _inflate(stream)
        except (_InflateError, ValueError):
            return None  # corrupt stream: PIL's path raises its own error
        if len(rows) != h * (1 + 3 * w):
            return None
        stream = zlib.compress(rows, 0)
    return Image.frombytes("RGB", (w, h), stream, "zip", "RGB", 0)


def decode(data: bytes, where: str = "image") -> Image.Image:
    """PNG/JPEG bytes -> RGB PIL image."""
    try:
        img = _png_rgb8(data)
        if img is not None:
            return img
        img = Image.open(io.BytesIO(data))
        img.load()
    except Exception as e:  # PIL raises several types for corrupt data
        raise ValueError(f"{where}: cannot decode image bytes ({len(data)} bytes): {e}") from e
    return img.convert("RGB") if img.mode != "RGB" else img


def resize(img: np.ndarray | Image.Image, size: int = 224, where: str = "image") -> Image.Image:
    """Bicubic resize to (size, size) (no-op when already that size)."""
    img = _to_pil(img, where)
    if img.size != (size, size):
        img = img.resize((size, size), Image.BICUBIC)
    return img


_RAMP = Image.frombytes("L", (256, 1), bytes(range(256)))
_ARANGE = np.arange(256, dtype=np.int64)


def blend_table(base: int, factor: float) -> list[int]:
    """`Image.blend(constant base, img, factor)` as a table over the 256 values of img (exact: PIL computes it)."""
    return list(Image.blend(Image.new("L", (256, 1), base), _RAMP, factor).tobytes())


def _l_mean(img: Image.Image) -> int:
    """`int(ImageStat.Stat(img.convert("L")).mean[0] + 0.5)`, the gray level ImageEnhance.Contrast blends with."""
    h = np.asarray(img.convert("L").histogram(), np.int64)
    return int(float(h @ _ARANGE) / int(h.sum()) + 0.5)


def _point(img: Image.Image, table: list[int]) -> Image.Image:
    """`img.point(table * bands)`, minus `Image.point`'s per-call `round()` over the 768 integer entries."""
    lut = table * len(img.getbands())
    try:
        return img._new(img.im.point(lut, None))
    except (AttributeError, TypeError):  # a Pillow without these internals: the public call, same pixels
        return img.point(lut)


def brightness(img: Image.Image, factor: float) -> Image.Image:
    """= ImageEnhance.Brightness(img).enhance(factor) (torchvision adjust_brightness on PIL)."""
    return _point(img, blend_table(0, factor))


def contrast(img: Image.Image, factor: float) -> Image.Image:
    """= ImageEnhance.Contrast(img).enhance(factor) (torchvision adjust_contrast on PIL)."""
    return _point(img, blend_table(_l_mean(img), factor))


def saturation(img: Image.Image, factor: float) -> Image.Image:
    """= ImageEnhance.Color(img).enhance(factor) (torchvision adjust_saturation on PIL)."""
    return ImageEnhance.Color(img).enhance(factor)


_OPS = (brightness, contrast, saturation)


def color_jitter(img: Image.Image, rng: np.random.Generator, strength=JITTER) -> Image.Image:
    """torchvision ColorJitter(b, c, s, 0): each factor ~ U[1-x, 1+x], applied in a random order.

    torchvision draws `randperm(4)` and skips hue (factor None); the order of the other three is uniform, as
    here. The factor 1.0 (strength 0) is an exact identity, as in PIL.
    """
    if img.mode != "RGB":
        raise ValueError(f"color_jitter: expected an RGB image, got mode {img.mode!r}")
    factors = [rng.uniform(max(0.0, 1 - x), 1 + x) for x in strength]
    for i in rng.permutation(3):
        img = _OPS[i](img, factors[i])
    return img


def preprocess(
    img: np.ndarray | Image.Image | bytes,
    size: int = 224,
    *,
    rng: np.random.Generator | None = None,
    where: str = "image",
) -> np.ndarray:
    """Encoded bytes or uint8 HWC -> uint8 [size, size, 3]; jitter when `rng` is given (training)."""
    pil = decode(img, where) if isinstance(img, (bytes, bytearray)) else _to_pil(img, where)
    pil = resize(pil, size, where)
    if rng is not None:
        pil = color_jitter(pil, rng)
    return np.asarray(pil, dtype=np.uint8)


def random_shift(img: np.ndarray, pad: int, rng: np.random.Generator) -> np.ndarray:
    """DrQ's random shift: edge-pad uint8 `[h w 3]` by `pad` pixels and crop back at a random offset.

    Translating the whole view by up to `pad` pixels teaches a from-scratch encoder positions relative to what
    is in the image rather than absolute pixel coordinates (Kostrikov et al., DrQ; the CNN baseline does it).
    """
    if pad <= 0:
        return img
    dy, dx = rng.integers(0, 2 * pad + 1, size=2)
    return shifted(img, int(dy) - pad, int(dx) - pad)


def shifted(img: np.ndarray, sy: int, sx: int) -> np.ndarray:
    """`out[y, x] = img[clip(y + sy), clip(x + sx)]`: np.pad(mode="edge") + crop at (pad + sy, pad + sx), as one
    window copy and edge fills (7x faster than np.pad on a 64-px view; same pixels)."""
    h, w = img.shape[:2]
    out = np.empty_like(img)
    y0, y1, x0, x1 = max(sy, 0), min(h + sy, h), max(sx, 0), min(w + sx, w)  # the source window
    oy0, oy1, ox0, ox1 = y0 - sy, y1 - sy, x0 - sx, x1 - sx  # where it lands
    out[oy0:oy1, ox0:ox1] = img[y0:y1, x0:x1]
    out[:oy0, ox0:ox1] = img[:1, x0:x1]  # edge rows above / below
    out[oy1:, ox0:ox1] = img[h - 1 :, x0:x1]
    out[:, :ox0] = out[:, ox0 : ox0 + 1]  # edge columns left / right (corners included)
    out[:, ox1:] = out[:, ox1 - 1 : ox1]
    return out


def encode(img: np.ndarray, fmt: str = "png", quality: int = 90) -> bytes:
    """uint8 HWC -> PNG/JPEG bytes (for writing datasets)."""
    buf = io.BytesIO()
    kw = {"quality": quality} if fmt.lower() in ("jpeg", "jpg") else {"compress_level": 1}
    _to_pil(img).save(buf, format="JPEG" if fmt.lower() in ("jpeg", "jpg") else "PNG", **kw)
    return buf.getvalue()
