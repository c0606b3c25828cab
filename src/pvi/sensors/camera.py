"""Camera images: strict JPEG decoding and zero-padded crops centred at a pixel."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from pvi.sensors.errors import SensorFileError, read_sensor_file

JPEG_SOI, JPEG_EOI = b"\xff\xd8", b"\xff\xd9"


def load_jpeg(path: str | Path, width: int, height: int, max_bytes: float | None = None) -> np.ndarray:
    """The RGB image (height, width, 3) uint8 of a JPEG file.

    Raises ``SensorFileError`` when the file is missing, is not a complete JPEG (start/end markers:
    libjpeg decodes a truncated file to a grey-filled image without failing), does not decode, or
    has another size than its calibration says.
    """
    blob = read_sensor_file(path, max_bytes)
    if not blob.startswith(JPEG_SOI):
        raise SensorFileError(path, "jpeg", "not a JPEG file (no start-of-image marker)")
    if not blob.rstrip(b"\x00").endswith(JPEG_EOI):
        raise SensorFileError(path, "jpeg", "truncated JPEG (no end-of-image marker)")
    size = jpeg_size(blob)  # from the frame header, before decoding: a header saying 30000 x 30000 would
    if size is not None and size != (width, height):  # have the decoder allocate gigabytes first
        raise SensorFileError(path, "image_size", f"image is {size[0]}x{size[1]} (JPEG frame header), the "
                                                  f"calibration says {width}x{height}")
    try:
        img = cv2.imdecode(np.frombuffer(blob, np.uint8), cv2.IMREAD_COLOR)
    except cv2.error as e:  # (out of memory in the decoder, a malformed stream it throws on)
        raise SensorFileError(path, "jpeg", f"JPEG does not decode: {str(e).strip().splitlines()[-1]}") from None
    if img is None:
        raise SensorFileError(path, "jpeg", "JPEG does not decode")
    if img.shape[:2] != (height, width):
        raise SensorFileError(path, "image_size", f"image is {img.shape[1]}x{img.shape[0]}, the "
                                                  f"calibration says {width}x{height}")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


SOF_MARKERS = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}  # start of frame
STANDALONE = {0x01, *range(0xD0, 0xD9)}  # markers without a length field (TEM, RSTn, SOI, EOI)


def jpeg_size(blob: bytes) -> tuple[int, int] | None:
    """(width, height) of a JPEG from its start-of-frame header (reads a few bytes, decodes
    nothing); None when no frame header is found before the image data."""
    i, n = 2, len(blob)
    while i + 4 <= n:
        if blob[i] != 0xFF:
            return None
        marker = blob[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker in STANDALONE:
            i += 2
            continue
        length = int.from_bytes(blob[i + 2:i + 4], "big")
        if marker in SOF_MARKERS:
            if i + 9 > n:
                return None
            return int.from_bytes(blob[i + 7:i + 9], "big"), int.from_bytes(blob[i + 5:i + 7], "big")
        if marker == 0xDA:  # start of scan without a frame header
            return None
        i += 2 + length
    return None


def crop_window(u: float, v: float, crop_px: int) -> tuple[int, int]:
    """Top-left pixel (x0, y0) of the ``crop_px`` square whose centre is (u, v).

    Pixel ``i`` has its centre at coordinate ``i`` (the projection's convention), so the crop
    ``x0 .. x0 + crop_px - 1`` has its centre at ``x0 + (crop_px - 1) / 2``.
    """
    half = (crop_px - 1) / 2.0
    return int(np.floor(u - half + 0.5)), int(np.floor(v - half + 0.5))


def crop(image: np.ndarray, u: float, v: float, crop_px: int, out_px: int) -> np.ndarray:
    """The ``crop_px`` x ``crop_px`` crop of ``image`` centred at (u, v), zero where it leaves the
    image, resized to ``out_px`` (area interpolation); uint8 (out_px, out_px, 3)."""
    h, w = image.shape[:2]
    x0, y0 = crop_window(u, v, crop_px)
    out = np.zeros((crop_px, crop_px, 3), np.uint8)
    xa, xb = max(x0, 0), min(x0 + crop_px, w)
    ya, yb = max(y0, 0), min(y0 + crop_px, h)
    if xa < xb and ya < yb:
        out[ya - y0:yb - y0, xa - x0:xb - x0] = image[ya:yb, xa:xb]
    if out_px == crop_px:
        return out
    return cv2.resize(out, (out_px, out_px), interpolation=cv2.INTER_AREA)
