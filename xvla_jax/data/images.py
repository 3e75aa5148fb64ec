"""Image preprocessing shared by the pipeline and serving (REFERENCE §4.3), PIL only.

Resize to `size x size` bicubic (aspect not kept), then in training ColorJitter(brightness=0.2,
contrast=0.2, saturation=0.2, hue=0) per view with torchvision's semantics (factors ~ U[0.8, 1.2], the three
ops in a random order, PIL ImageEnhance = torchvision's PIL path). Outputs stay uint8 HWC RGB; ImageNet
normalization happens on device in the model.
"""

from __future__ import annotations

import io

import numpy as np
from PIL import Image, ImageEnhance

JITTER = (0.2, 0.2, 0.2)  # brightness, contrast, saturation (hue 0)
_ENHANCERS = (ImageEnhance.Brightness, ImageEnhance.Contrast, ImageEnhance.Color)


def _to_pil(img: np.ndarray | Image.Image, where: str = "image") -> Image.Image:
    if isinstance(img, Image.Image):
        return img.convert("RGB") if img.mode != "RGB" else img
    a = np.asarray(img)
    if a.dtype != np.uint8 or a.ndim != 3 or a.shape[-1] != 3:
        raise ValueError(f"{where}: expected uint8 [h, w, 3] RGB, got {a.dtype} {a.shape}")
    return Image.fromarray(a)


def decode(data: bytes, where: str = "image") -> Image.Image:
    """PNG/JPEG bytes -> RGB PIL image."""
    try:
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


def color_jitter(img: Image.Image, rng: np.random.Generator, strength=JITTER) -> Image.Image:
    """torchvision ColorJitter(b, c, s, 0): each factor ~ U[1-x, 1+x], applied in a random order."""
    factors = [rng.uniform(max(0.0, 1 - x), 1 + x) for x in strength]
    for i in rng.permutation(3):
        img = _ENHANCERS[i](img).enhance(factors[i])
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


def encode(img: np.ndarray, fmt: str = "png", quality: int = 90) -> bytes:
    """uint8 HWC -> PNG/JPEG bytes (for writing datasets)."""
    buf = io.BytesIO()
    kw = {"quality": quality} if fmt.lower() in ("jpeg", "jpg") else {"compress_level": 1}
    _to_pil(img).save(buf, format="JPEG" if fmt.lower() in ("jpeg", "jpg") else "PNG", **kw)
    return buf.getvalue()
