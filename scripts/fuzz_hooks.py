"""Schemathesis hooks for scripts/fuzz-api.sh.

The step's `image` is `format: byte` in the OpenAPI document, and the server needs more than
base64: the bytes must decode as a PNG or JPEG, which no JSON Schema can say. Schemathesis' own
`byte` strategy draws random bytes, so every step it posts would be refused as `invalid_image` (422)
and flagged as a valid request rejected. This hook teaches it what a valid value is: the base64 of a
real PNG, of any size from 1x1 to 64x64 and any content, so positive cases reach the model. The
invalid ones (not base64, not an image) still come from Schemathesis' negative mode.
"""

import base64
import struct
import zlib

import schemathesis
from hypothesis import strategies as st


def _chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


def png_base64(width: int, height: int, pixels: bytes) -> str:
    """An 8-bit RGB PNG of width x height whose pixels repeat `pixels`, as padded base64."""
    row_bytes = width * 3
    raw = bytearray()
    for y in range(height):
        raw.append(0)  # filter type 0 (none) for each scanline
        start = (y * row_bytes) % len(pixels)
        raw.extend((pixels * (row_bytes // len(pixels) + 2))[start : start + row_bytes])
    png = (
        b"\x89PNG\r\n\x1a\n"
        + _chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0))
        + _chunk(b"IDAT", zlib.compress(bytes(raw)))
        + _chunk(b"IEND", b"")
    )
    return base64.b64encode(png).decode("ascii")


schemathesis.openapi.format(
    "byte",
    st.builds(
        png_base64,
        st.integers(min_value=1, max_value=64),
        st.integers(min_value=1, max_value=64),
        st.binary(min_size=1, max_size=48),
    ),
)
