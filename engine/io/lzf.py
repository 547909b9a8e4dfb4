"""LZF decompression (liblzf's block format, as PCL's ``binary_compressed`` PCD uses it)."""

from __future__ import annotations


def lzf_decompress(data: bytes, size: int) -> bytes:
    """Decompress an LZF block (liblzf's format, as PCL writes it) of ``size`` bytes.

    Control byte ``c < 32``: ``c + 1`` literal bytes follow.  Otherwise a back reference of
    length ``(c >> 5) + 2`` (``7`` means one more length byte follows) at distance
    ``((c & 31) << 8 | next byte) + 1``.  Raises ``ValueError`` on corrupt input.
    """
    out = bytearray()
    i, n = 0, len(data)
    while i < n:
        c = data[i]
        i += 1
        if c < 32:
            run = c + 1
            if i + run > n:
                raise ValueError("literal run past the end of the data")
            out += data[i:i + run]
            i += run
        else:
            length = c >> 5
            if length == 7:
                if i >= n:
                    raise ValueError("back reference cut short")
                length += data[i]
                i += 1
            if i >= n:
                raise ValueError("back reference cut short")
            dist = ((c & 31) << 8 | data[i]) + 1
            i += 1
            length += 2
            if dist > len(out):
                raise ValueError("back reference before the start of the data")
            start = len(out) - dist
            if dist >= length:
                out += out[start:start + length]
            else:  # overlapping copy: the last ``dist`` bytes repeat
                out += (out[start:] * (length // dist + 1))[:length]
        if len(out) > size:
            raise ValueError(f"decompresses to more than the declared {size} bytes")
    if len(out) != size:
        raise ValueError(f"decompresses to {len(out)} bytes, header declares {size}")
    return bytes(out)
