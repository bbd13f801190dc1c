"""The recording file: the stream a viewer received, in MCAP, with seek points; read back as hostile input.

Layout
------
An MCAP file (https://mcap.dev) of profile ``flatcloud``, zstd-compressed chunks, one schema:
``flatcloud.v1.Frame``, encoding ``protobuf``, with proto/flatcloud.proto embedded as a FileDescriptorSet, so
the ``mcap`` CLI and Foxglove can open it.  Each message is one wire Frame, the bytes as the viewer received them.

* channel ``/flatcloud/stream``: what tells the weather, in the order it came: the Welcome (it starts a
  *segment*: one epoch of the origin), every SceneUpdate, every frame (Keyframe / Delta, or CellKeyframe /
  CellDelta).  ``log_time``: when it arrived (ns since the Unix epoch, never decreasing); ``publish_time``: the
  server's ``sent_at`` (or ``log_time``); ``sequence``: its tick (mod 2³²).
* channel ``/flatcloud/seek``: the recorder's seek points, every ``keyframe_every`` ticks: the SceneUpdate of the
  weather in force (its first tick), then a keyframe of the tick just recorded.  Each point opens a chunk, so a
  reader seeks to the point's chunk and reads on from there.
* metadata ``flatcloud`` (first): format version, source, codec, keyframe_every; ``flatcloud.index`` (at the
  end, when the recorder finished): the seek points as ``[segment, tick, log_time]`` and the ticks of each segment.

A file that ends mid-write (the recorder was killed) has no summary: it is read linearly, up to its last
complete chunk (the recorder closes a chunk at least every second).

Reading
-------
Every record is checked before it is used: the profile and format, record and chunk sizes (at most
:data:`MAX_CHUNK_BYTES` decompressed, checked before decompressing), the compression, each message's channel, and
each frame decoded by the protocol's own decoder.  Anything else is a :class:`RecordingError` (exit 2) naming the
file and what is wrong; a truncated file is not an error but :attr:`Reader.truncated`.
"""

from __future__ import annotations

import json
import struct
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from flatcloud.core.errors import BadInput
from flatcloud.proto import limits
from flatcloud.proto import messages

PROFILE = "flatcloud"
FORMAT_VERSION = "1"
SCHEMA_NAME = "flatcloud.v1.Frame"
STREAM, SEEK = "/flatcloud/stream", "/flatcloud/seek"
#: the recorder's chunk size (MCAP's default) and the longest a chunk stays open
CHUNK_BYTES = 1 << 20
FLUSH_EVERY_S = 1.0
#: seconds of weather between seek points unless told
SEEK_EVERY_S = 5.0
#: largest chunk a reader decompresses: a chunk is closed once past CHUNK_BYTES, so it holds at most that and one more
#: message, whose frame is at most the protocol's MAX_FRAME_BYTES (the records' headers fit the last MiB)
MAX_CHUNK_BYTES = CHUNK_BYTES + limits.MAX_FRAME_BYTES + (1 << 20)


class RecordingError(BadInput):
    """A file that is not a flatcloud recording, or is corrupt (exit 2)."""


def seek_interval(tick_hz: float) -> int:
    """Ticks between seek points at ``tick_hz`` unless told: about :data:`SEEK_EVERY_S` of weather."""
    return max(1, round(SEEK_EVERY_S * tick_hz))


def descriptor_set() -> bytes:
    """proto/flatcloud.proto as a serialized FileDescriptorSet (the schema MCAP readers decode the frames with)."""
    from google.protobuf import descriptor_pb2

    from flatcloud.proto import flatcloud_pb2

    fds = descriptor_pb2.FileDescriptorSet()
    flatcloud_pb2.DESCRIPTOR.CopyToProto(fds.file.add())
    return fds.SerializeToString()


@dataclass(frozen=True)
class SeekPoint:
    segment: int
    tick: int
    log_time: int


@dataclass(frozen=True)
class Entry:
    """One message of the file: its channel, arrival time (ns), the frame's bytes and the decoded frame."""

    channel: str
    log_time: int
    data: bytes
    message: messages.Message


@dataclass
class Info:
    """What the ``flatcloud`` metadata says."""

    source: str = ""
    codec: str = "cells"
    keyframe_every: int = 0


class Index:
    """A recording's seek points and each segment's [first, last] frame tick, built message by message: as the writer
    writes them (its ``flatcloud.index``), and as a reader reads a file that has none."""

    def __init__(self) -> None:
        self.seek_points: list[SeekPoint] = []
        self.segments: list[list[int]] = []          # [first tick, last tick] per segment (-1: no frame yet)
        self.frames = 0
        self._scene_at: int | None = None            # log time of the last seek point's SceneUpdate

    def add(self, channel: str, message: messages.Message, log_time: int) -> None:
        if channel == STREAM and isinstance(message, messages.Welcome):
            self.segments.append([-1, -1])
        elif channel == STREAM and isinstance(message, messages.FRAME_MESSAGES) and self.segments:
            seg = self.segments[-1]
            seg[0] = message.tick if seg[0] < 0 else seg[0]
            seg[1] = message.tick
            self.frames += 1
        elif channel == SEEK and isinstance(message, messages.SceneUpdate):
            self._scene_at = log_time
        elif channel == SEEK and isinstance(message, messages.FRAME_MESSAGES) and self._scene_at == log_time:
            self.seek(message.tick, log_time)

    def seek(self, tick: int, log_time: int) -> None:
        """A seek point (its SceneUpdate and keyframe) at ``tick``, written at ``log_time`` in the current segment."""
        if self.segments:
            self.seek_points.append(SeekPoint(len(self.segments) - 1, tick, log_time))


class Writer:
    """Write a recording to ``stream`` (an open binary file, the caller's to close) from ``source`` in ``codec``."""

    def __init__(self, stream, source: str, codec: str, keyframe_every: int) -> None:
        from mcap.writer import CompressionType
        from mcap.writer import Writer as McapWriter

        import flatcloud

        self._w = McapWriter(stream, chunk_size=CHUNK_BYTES, compression=CompressionType.ZSTD)
        self._w.start(PROFILE, f"flatcloud {flatcloud.__version__}")
        schema = self._w.register_schema(SCHEMA_NAME, "protobuf", descriptor_set())
        self._channels = {name: self._w.register_channel(name, "protobuf", schema) for name in (STREAM, SEEK)}
        self._w.add_metadata(PROFILE, {"format": FORMAT_VERSION, "source": source, "codec": codec,
                                       "keyframe_every": str(keyframe_every)})
        self._last_time = 0
        self.index = Index()

    def stream(self, data: bytes, message: messages.Message, log_time_ns: int) -> None:
        """One message as the viewer received it (a Welcome, a SceneUpdate or a frame)."""
        t = self._last_time = max(self._last_time, int(log_time_ns))    # never decreasing (a clock step back)
        tick = getattr(message, "tick", 0)
        sent = getattr(message, "sent_at_us", 0)
        self._w.add_message(self._channels[STREAM], t, data, sent * 1000 if sent else t, tick & 0xFFFFFFFF)
        self.index.add(STREAM, message, t)

    def seek_point(self, scene: bytes, keyframe: bytes, tick: int) -> None:
        """A seek point at ``tick``: the weather in force (SceneUpdate bytes) and a keyframe of that tick, in a new chunk."""
        self._w.flush()                              # the point opens a chunk
        t = self._last_time
        for data in (scene, keyframe):
            self._w.add_message(self._channels[SEEK], t, data, t, tick & 0xFFFFFFFF)
        self.index.seek(tick, t)

    def flush(self) -> None:
        """Close the chunk in progress and hand it to the OS (a reader gets everything before a kill)."""
        self._w.flush()

    def finish(self) -> None:
        self._w.flush()
        index = self.index
        self._w.add_metadata(f"{PROFILE}.index", {
            "seek": json.dumps([[p.segment, p.tick, p.log_time] for p in index.seek_points]),
            "segments": json.dumps(index.segments), "frames": str(index.frames)})
        self._w.finish()


class Reader:
    """A recording opened for reading: checked header and metadata, then :meth:`entries` from the start or a chunk."""

    def __init__(self, path: str | Path) -> None:
        self.path = str(path)
        try:
            self._file = open(self.path, "rb")
        except OSError as exc:
            raise RecordingError(f"cannot read recording {self.path}: {exc.strerror or exc}") from None
        self.truncated = False
        self._channels: dict[int, str] = {}
        self._summary = None
        try:
            self._open()
        except BaseException:
            self._file.close()
            raise

    def close(self) -> None:
        self._file.close()

    def __enter__(self) -> "Reader":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _bad(self, what: str) -> RecordingError:
        return RecordingError(f"{self.path}: {what}")

    def _open(self) -> None:
        from mcap.records import Header, Metadata

        head = self._file.read(8)
        if head != b"\x89MCAP0\r\n":
            raise self._bad("not an MCAP file (no MCAP magic at the start)" if head else "empty file, not a recording")
        self._file.seek(0)
        records = self._records(0, skip_magic=False)
        first = next(records, None)
        if not isinstance(first, Header):
            raise self._bad("not an MCAP file (no header record)")
        if first.profile != PROFILE:
            raise self._bad(f"an MCAP file of profile {first.profile[:40]!r}, not a flatcloud recording")
        meta = None
        for record in records:
            if isinstance(record, Metadata):
                meta = record
                break
        if meta is None or meta.name != PROFILE:
            raise self._bad("no flatcloud metadata record: not a flatcloud recording")
        m = meta.metadata
        if m.get("format") != FORMAT_VERSION:
            raise self._bad(f"recording format {str(m.get('format'))[:20]!r}; this flatcloud reads format {FORMAT_VERSION}")
        if m.get("codec") not in ("cells", "atlas"):
            raise self._bad(f"codec {str(m.get('codec'))[:20]!r} in the metadata is neither cells nor atlas")
        try:
            every = int(m.get("keyframe_every", "0"))
        except ValueError:
            raise self._bad("keyframe_every in the metadata is not a number") from None
        self.info = Info(m.get("source", "")[:1024], m["codec"], every)
        self._summary = self._read_summary()

    # -- records ----------------------------------------------------------------------------
    def _records(self, offset: int, skip_magic: bool = True):
        """Records from ``offset``, chunks opened after their sizes are checked; stops at a truncation."""
        from mcap.exceptions import EndOfFile, McapError
        from mcap.records import Channel, Chunk
        from mcap.stream_reader import StreamReader, breakup_chunk

        self._file.seek(offset)
        reader = StreamReader(self._file, skip_magic=skip_magic, emit_chunks=True, record_size_limit=MAX_CHUNK_BYTES)
        records = reader.records
        while True:
            try:
                record = next(records)
            except StopIteration:
                return
            except (EndOfFile, struct.error):
                self.truncated = True
                return
            except McapError as exc:
                raise self._bad(f"corrupt MCAP record: {exc}") from None
            except (ValueError, UnicodeDecodeError, OverflowError, MemoryError) as exc:
                raise self._bad(f"corrupt MCAP record ({type(exc).__name__}: {str(exc)[:120]})") from None
            if isinstance(record, Chunk):
                self._check_chunk(record)
                try:
                    inner = breakup_chunk(record, validate_crc=True)
                except Exception as exc:         # zstd, CRC, struct errors of a damaged chunk: all one answer
                    raise self._bad(f"corrupt chunk ({type(exc).__name__}: {str(exc)[:120]})") from None
                for r in inner:
                    if isinstance(r, Channel):
                        self._channels[r.id] = r.topic
                    yield r
                continue
            if isinstance(record, Channel):
                self._channels[record.id] = record.topic
            yield record

    def _check_chunk(self, chunk) -> None:
        if chunk.compression not in ("", "zstd"):
            raise self._bad(f"chunk compressed with {chunk.compression[:20]!r}; recordings use zstd")
        if chunk.uncompressed_size > MAX_CHUNK_BYTES:
            raise self._bad(f"chunk of {chunk.uncompressed_size} bytes decompressed; at most {MAX_CHUNK_BYTES} are read")
        if chunk.compression == "zstd":
            import zstandard

            try:
                size = zstandard.frame_content_size(chunk.data)
            except zstandard.ZstdError as exc:
                raise self._bad(f"corrupt chunk (zstd: {exc})") from None
            if size != chunk.uncompressed_size:
                raise self._bad(f"chunk's zstd frame holds {size} bytes, its record says {chunk.uncompressed_size}")

    def _read_summary(self):
        """The summary section (chunk indexes, channels, metadata indexes), or None for a file that has none."""
        from mcap.exceptions import McapError
        from mcap.reader import SeekingReader

        try:
            self._file.seek(0)
            summary = SeekingReader(self._file, record_size_limit=MAX_CHUNK_BYTES).get_summary()
        except (McapError, struct.error, ValueError, UnicodeDecodeError, OverflowError, OSError):
            self.truncated = True                      # no footer: written up to a kill; read linearly
            return None
        if summary is not None:
            self._channels.update({cid: ch.topic for cid, ch in summary.channels.items()})
        return summary

    # -- messages ---------------------------------------------------------------------------
    def entries(self, start_log_time: int | None = None) -> Iterator[Entry]:
        """Every message in file order, decoded; with ``start_log_time``, those from that time on (read from the first
        chunk that reaches it)."""
        from mcap.records import Message

        offset, skip = 0, False
        if start_log_time is not None and self._summary is not None:
            chunks = sorted(self._summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
            # the first chunk that reaches the time: every message at or after it is in it or later (times never decrease)
            later = [c for c in chunks if c.message_end_time >= start_log_time]
            if later:
                offset, skip = later[0].chunk_start_offset, True
        for record in self._records(offset, skip_magic=skip):
            if not isinstance(record, Message):
                continue
            if start_log_time is not None and record.log_time < start_log_time:
                continue
            topic = self._channels.get(record.channel_id)
            if topic not in (STREAM, SEEK):
                raise self._bad(f"a message on channel {record.channel_id} ({str(topic)[:40]}), not one a recording has")
            try:
                msg = messages.decode(record.data)
            except messages.ProtocolError as exc:
                raise self._bad(f"a message at {record.log_time} ns is not a flatcloud frame: {exc.message}") from None
            yield Entry(topic, record.log_time, record.data, msg)

    def index(self) -> tuple[list[SeekPoint], list[list[int]]] | None:
        """The seek points and segment ticks the recorder wrote when it finished (None: the file has no index)."""
        from mcap.records import Metadata

        if self._summary is None:
            return None
        found = [i for i in self._summary.metadata_indexes if i.name == f"{PROFILE}.index"]
        if not found:
            return None
        records = self._records(found[-1].offset)
        record = next(records, None)
        if not isinstance(record, Metadata):
            raise self._bad("the metadata index points at no metadata record")
        try:
            seek = [SeekPoint(int(s), int(t), int(lt)) for s, t, lt in json.loads(record.metadata["seek"])]
            segments = [[int(a), int(b)] for a, b in json.loads(record.metadata["segments"])]
        except (KeyError, ValueError, TypeError) as exc:
            raise self._bad(f"corrupt flatcloud.index metadata ({type(exc).__name__})") from None
        return seek, segments


    def scan(self) -> tuple[list[SeekPoint], list[list[int]]]:
        """The seek points and each segment's [first, last] frame tick: from the index, or read through once when
        the file has none (a recorder that was killed)."""
        held = self.index()
        if held is not None:
            return held
        index = Index()
        for e in self.entries():
            index.add(e.channel, e.message, e.log_time)
        return index.seek_points, index.segments


def open_recording(path: str | Path) -> Reader:
    """Open ``path`` for reading (RecordingError names what is wrong with it)."""
    return Reader(path)


__all__ = ["Entry", "Info", "Reader", "RecordingError", "SeekPoint", "Writer", "open_recording"]
