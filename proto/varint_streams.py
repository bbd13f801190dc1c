"""Streams of strictly increasing integers, as the cell codec sends them (sans-I/O): LEB128 gaps in one zstd frame.

A stream is ``u32 count``, then, if count > 0, ``u32 frame_bytes`` and one zstd frame (content size stated)
of ``count`` varints: the gaps ``p[0], p[1] - p[0] - 1, ...`` (proto/README.md, "Cell codec").  Decoding never
trusts the sender: counts, lengths and content sizes are checked against the caller's bounds before anything is
decompressed, and values are handed on a chunk at a time, so memory stays bounded by the grid, not the frame."""

from __future__ import annotations

import struct

import numpy as np
import zstandard

from flatcloud.proto import limits
from flatcloud.proto.messages import ErrorCode, ProtocolError

DEFAULT_ZSTD_LEVEL = 1
_U32 = struct.Struct("<I")


class CellCodecError(ProtocolError):
    """A cell payload that does not fit the known grid or is corrupt."""

    def __init__(self, message: str, code: ErrorCode = ErrorCode.BAD_FRAME) -> None:
        super().__init__(code, message)


def varints(values: np.ndarray) -> bytes:
    """LEB128 of non-negative integers (vectorised)."""
    v = np.asarray(values, dtype=np.uint64)
    if v.size == 0:
        return b""
    nbytes = np.ones(v.shape, dtype=np.int64)
    for j in range(1, 10):
        nbytes += v >= np.uint64(1 << (7 * j))
    width = int(nbytes.max())
    cols = np.arange(width, dtype=np.uint64)
    digits = ((v[:, None] >> (np.uint64(7) * cols)) & np.uint64(0x7F)).astype(np.uint8)
    digits[np.arange(width)[None, :] < (nbytes[:, None] - 1)] |= 0x80
    return digits[np.arange(width)[None, :] < nbytes[:, None]].tobytes()


def max_varint_bytes(limit: int) -> int:
    """Bytes of the longest varint of a value < limit."""
    return max(1, -(-max(limit - 1, 1).bit_length() // 7))


def parse_varints(raw: bytes, count: int, limit: int, what: str) -> np.ndarray:
    """Exactly ``count`` canonical varints each < ``limit`` filling ``raw`` (int64)."""
    b = np.frombuffer(raw, dtype=np.uint8)
    ends = np.flatnonzero(b < 0x80)
    if len(ends) != count or (count and ends[-1] != len(b) - 1):
        raise CellCodecError(f"{what}: holds {len(ends)} complete numbers in {len(b)} bytes, expected {count}")
    starts = np.concatenate(([0], ends[:-1] + 1))
    lengths = ends - starts + 1
    width = max_varint_bytes(limit)
    if lengths.max() > width:
        raise CellCodecError(f"{what}: a number of {int(lengths.max())} bytes, the grid allows at most {width}")
    if (b[ends[lengths > 1]] == 0).any():
        raise CellCodecError(f"{what}: a number is not in its shortest form")
    out = np.zeros(count, dtype=np.int64)
    for j in range(int(lengths.max())):
        sel = lengths > j
        out[sel] |= (b[starts[sel] + j] & 0x7F).astype(np.int64) << (7 * j)
    if (out >= limit).any():
        raise CellCodecError(f"{what}: a value of {int(out.max())}, the grid allows less than {limit}")
    return out


class Reader:
    def __init__(self, payload: bytes, what: str) -> None:
        self.data, self.pos, self.what = memoryview(payload), 0, what

    def take(self, n: int, what: str) -> memoryview:
        if n > len(self.data) - self.pos:
            raise CellCodecError(f"{self.what}: truncated in {what} ({len(self.data) - self.pos} bytes left, {n} needed)")
        out = self.data[self.pos:self.pos + n]
        self.pos += n
        return out

    def u32(self, what: str) -> int:
        return _U32.unpack(self.take(4, what))[0]

    def end(self) -> None:
        if self.pos != len(self.data):
            raise CellCodecError(f"{self.what}: {len(self.data) - self.pos} bytes of trailing data")


def declared_size(frame: bytes, low: int, high: int, what: str) -> int:
    """The content size one zstd frame declares, refused unless in [low, high] (read from its header only)."""
    try:
        declared = zstandard.frame_content_size(frame)
    except zstandard.ZstdError:
        raise CellCodecError(f"{what} is not a zstd frame") from None
    if declared < 0:
        raise CellCodecError(f"{what}: zstd frame does not state its content size")
    if not low <= declared <= high:
        code = ErrorCode.TOO_LARGE if declared > high else ErrorCode.BAD_FRAME
        raise CellCodecError(f"{what} declares {declared} bytes, the grid allows {low}..{high}", code)
    return declared


def checked_decompress(frame: bytes, low: int, high: int, what: str) -> bytes:
    """Decompress one zstd frame whose declared content size must be in [low, high]; checked first."""
    declared = declared_size(frame, low, high, what)
    try:
        raw = zstandard.ZstdDecompressor().decompress(frame, max_output_size=declared, allow_extra_data=False)
    except zstandard.ZstdError as exc:
        raise CellCodecError(f"{what}: corrupt zstd data ({exc})") from None
    if len(raw) != declared:
        raise CellCodecError(f"{what} decompressed to {len(raw)} bytes, it declares {declared}")
    return raw


#: Compressed bytes of a stream fed to zstd at a time.  A zstd block yields at most 128 KiB and takes at least
#: 4 bytes, so no piece decompresses to more than 4 MiB: what bounds a decoder's scratch for a stream of any
#: count (proto/README.md, "Viewer memory").
STREAM_PIECE_BYTES = 128


def decompressed_pieces(frame: bytes, low: int, high: int, what: str):
    """The content of one zstd frame (declared size in [low, high], checked first) a bounded piece at a time;
    a frame that ends short of the payload (trailing data) or holds other than its declared size is refused,
    and so is one whose window (what streaming allocates) is over ``MAX_STREAM_WINDOW_BYTES``."""
    declared = declared_size(frame, low, high, what)
    window = zstandard.get_frame_parameters(frame).window_size      # single-segment frames: the content size
    if window > limits.MAX_STREAM_WINDOW_BYTES:
        raise CellCodecError(f"{what}: its zstd frame has a window of {window} bytes, a stream may have at most "
                             f"{limits.MAX_STREAM_WINDOW_BYTES}", ErrorCode.TOO_LARGE)
    d = zstandard.ZstdDecompressor(max_window_size=limits.MAX_STREAM_WINDOW_BYTES).decompressobj()
    got = fed = 0
    try:
        while fed < len(frame) and not d.eof:
            piece = d.decompress(frame[fed:fed + STREAM_PIECE_BYTES])
            fed += STREAM_PIECE_BYTES
            got += len(piece)
            if got > declared:
                raise CellCodecError(f"{what} decompresses past the {declared} bytes it declares")
            if piece:
                yield piece
    except zstandard.ZstdError as exc:
        raise CellCodecError(f"{what}: corrupt zstd data ({exc})") from None
    if not d.eof:
        raise CellCodecError(f"{what}: zstd frame cut short")
    if d.unused_data or fed < len(frame):
        raise CellCodecError(f"{what}: trailing bytes after its zstd frame")
    if got != declared:
        raise CellCodecError(f"{what} decompressed to {got} bytes, it declares {declared}")


#: Values of a stream parsed at a time (each costs a few dozen bytes of scratch while parsed).
STREAM_CHUNK_VALUES = 1 << 16


def stream_values(frame: bytes, count: int, limit: int, what: str):
    """Exactly ``count`` canonical varints each < ``limit`` from one zstd frame, as int64 arrays of at most
    STREAM_CHUNK_VALUES values: never more than one chunk of them (and one piece of bytes) in memory."""
    width = max_varint_bytes(limit)
    take = max(STREAM_CHUNK_VALUES, width)      # bytes parsed at a time: each holds a terminator, or is refused
    buf, seen, done = bytearray(), 0, False
    pieces = decompressed_pieces(frame, count, count * width, what)
    while not done:
        for piece in pieces:
            buf += piece
            if len(buf) >= take:
                break
        else:
            done = True
        while len(buf) >= take or (done and buf):
            data = bytes(buf[:take])
            ends = np.flatnonzero(np.frombuffer(data, dtype=np.uint8) < 0x80)
            cut = int(ends[-1]) + 1 if len(ends) else 0
            if len(data) - cut >= width:
                raise CellCodecError(f"{what}: a number longer than {width} bytes, the most the grid allows")
            if not cut:
                raise CellCodecError(f"{what}: ends inside a number")
            del buf[:cut]
            seen += len(ends)
            if seen > count:
                raise CellCodecError(f"{what}: holds more than the {count} numbers it states")
            yield parse_varints(data[:cut], len(ends), limit, what)
    if seen != count:
        raise CellCodecError(f"{what}: holds {seen} complete numbers, expected {count}")


def compress_stream(z: zstandard.ZstdCompressor, level: int, content: bytes) -> bytes:
    """One stream frame; content past ``MAX_STREAM_WINDOW_BYTES`` gets a window capped there (viewers refuse more)."""
    if len(content) <= limits.MAX_STREAM_WINDOW_BYTES:
        return z.compress(content)          # zstd's window never exceeds the content it knows
    params = zstandard.ZstdCompressionParameters.from_level(level, source_size=len(content), write_content_size=1,
                                                            window_log=limits.MAX_STREAM_WINDOW_BYTES.bit_length() - 1)
    return zstandard.ZstdCompressor(compression_params=params).compress(content)


def encode_stream(z: zstandard.ZstdCompressor, sorted_values: np.ndarray, level: int = DEFAULT_ZSTD_LEVEL) -> bytes:
    v = np.asarray(sorted_values, dtype=np.int64)
    if v.size == 0:
        return _U32.pack(0)
    frame = compress_stream(z, level, varints(np.diff(v, prepend=-1) - 1))
    return _U32.pack(len(v)) + _U32.pack(len(frame)) + frame


def decode_stream(r: Reader, universe: int, what: str, total: int | None = None):
    """A strictly increasing sequence of values < ``universe`` (positions), or with ``total``
    given, ``count`` raw non-negative values whose sum is at most ``total`` (runs): int64 arrays of
    consecutive values, a chunk at a time (the header is read here, the frame's size checked before the first)."""
    count = r.u32(f"{what} count")
    bound = universe if total is None else total + 1
    max_count = universe if total is None else 2 * universe
    if count > max_count:
        raise CellCodecError(f"{what}: {count} entries, the grid has room for at most {max_count}", ErrorCode.TOO_LARGE)
    if count == 0:
        return iter(())
    frame_bytes = r.u32(f"{what} frame size")
    frame = bytes(r.take(frame_bytes, f"{what} frame"))

    def chunks():                       # the frame's declared size is checked before its first piece

        last, covered = -1, 0
        for values in stream_values(frame, count, bound, what):
            if total is not None:
                covered += int(values.sum())
                if covered > total:
                    raise CellCodecError(f"{what}: runs cover {covered} cells, the grid has {total}")
                yield values
                continue
            positions = np.cumsum(values + 1) + last
            last = int(positions[-1])
            if last >= universe:
                raise CellCodecError(f"{what}: position {last} lies outside the {universe} cells it numbers")
            yield positions
    return chunks()
