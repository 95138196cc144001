"""CRC-32 (ISO-HDLC, the polynomial of zlib and of the MCAP specification) at memory speed.

Every log byte is checksummed three times: the writer's chunk CRC over the uncompressed records, its
data-section CRC over the file, and the reader's chunk check. ``zlib.crc32`` of CPython's bundled zlib
runs at about 1.8 GB/s on the development machine, which made the CRCs about a sixth of a Monte Carlo
run; zlib-ng's SIMD implementation gives the same values at about 10 GB/s (docs/performance.md).
"""

try:
    from zlib_ng.zlib_ng import crc32
except ImportError:  # a platform without zlib-ng wheels: the same values, ~5x slower
    from zlib import crc32

__all__ = ["crc32"]
