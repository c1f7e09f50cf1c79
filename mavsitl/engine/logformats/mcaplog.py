"""``.mcap``: one channel per stream, JSON messages with a JSON Schema each, for Foxglove and
PlotJuggler.

Channels (topics): ``/mavsitl/state`` (the engine's rows, schema ``mavsitl.State``), and one per
sensor stream: ``/mavsitl/imu``, ``/mavsitl/mag``, ``/mavsitl/baro``, ``/mavsitl/gps``. A message is a
JSON object of every column (a vector as an array; NaN and infinities as ``null``, which JSON has
no number for); its schema names each property with its ``unit`` and ``description`` and says the
width of each array. Log and publish times are nanoseconds since the UNIX epoch: the run's
``start_unix_us`` plus the simulated time, so a viewer's timeline is simulated time. The metadata
record ``mavsitl`` holds the log's metadata JSON (key ``json``: the .npz's ``metadata_json``), and
``mavsitl.end`` (written at close) the same with what is known only at the end (touchdowns, the
run's outcome).

The file is written with the ``mcap`` package's record classes; the message records themselves are
packed here (the package's ``Writer.add_message`` costs ~15 µs a message on the 2-core CI VM, ~35 µs
per 4 ms block at 250 Hz IMU: over the 10 % budget at --speed max). Rows are copied into a
structured chunk as they come (``add``) and the sensor samples come in batches (``add_samples``,
from :class:`SensorTap`, before each flush); both are encoded at the flush: one orjson call per
batch, the record headers and index entries packed in numpy, each channel's MessageIndex packed in
one call. Messages go to a chunk (zstd level 1 when ``zstandard`` is installed, as the mcap package
needs anyway: smaller than level 3 on this JSON and twice as fast, ~4 µs per block) that is written
with its message indexes every ``flush_rows`` rows (1 s at 50 Hz), so a SIGKILL loses at most the
current chunk and leaves a file without its summary and footer: ``mcap``'s non-seeking reader
(``mcap.stream_reader.StreamReader``) reads every chunk before the cut. Within a chunk the rows
precede the samples of their second (the message indexes give each message's time; readers order by
them). ``close()`` writes the
summary (schemas, channels, statistics, chunk and metadata indexes) and the footer.
"""

from __future__ import annotations

import os
import struct
import zlib
from collections.abc import Mapping
from typing import Any

import numpy as np
import orjson

from mavsitl.engine.logformats import StreamingWriter
from mavsitl.engine.recorder import LogSchema

__all__ = ["STATE_TOPIC", "McapLogWriter", "json_schema", "topic_of"]

STATE_TOPIC = "/mavsitl/state"
_MAGIC = b"\x89MCAP0\r\n"
_MSG = struct.Struct("<BQHIQQ")  # opcode, record length, channel id, sequence, log time, publish time
_MSG_FIXED = 2 + 4 + 8 + 8
_MSG_DTYPE = np.dtype([("opcode", "u1"), ("length", "<u8"), ("channel", "<u2"), ("sequence", "<u4"),
                       ("log_time", "<u8"), ("publish_time", "<u8")])  # packed: _MSG's layout
_OPT = orjson.OPT_SERIALIZE_NUMPY


def topic_of(stream: str) -> str:
    return f"/mavsitl/{stream}"


def json_schema(name: str, schema: LogSchema) -> dict:
    """The JSON Schema of one message: every column a property with its unit and doc."""
    props: dict[str, Any] = {}
    for c in schema.columns:
        # One type name each: Foxglove's and Lichtblick's schema readers refuse a list of types. A NaN
        # (unknown) is written as null, which the description says.
        scalar: dict[str, Any] = ({"type": "boolean"} if c.dtype.kind == "b" else
                                  {"type": "integer"} if c.dtype.kind in "iu" else
                                  {"type": "number"})
        if c.width:
            prop = {"type": "array", "items": scalar, "minItems": c.width, "maxItems": c.width}
        else:
            prop = dict(scalar)
        prop["unit"] = c.unit
        prop["description"] = (f"{c.doc} [{c.unit}]" if c.doc else f"[{c.unit}]") + (
            "; null: unknown" if c.dtype.kind == "f" else "")
        props[c.name] = prop
    return {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": name, "type": "object",
            "properties": props, "required": list(schema.names), "additionalProperties": False}


def _compressor() -> tuple[str, Any]:
    try:
        import zstandard
    except ImportError:
        return "", None
    return "zstd", zstandard.ZstdCompressor(level=1).compress


class McapLogWriter(StreamingWriter):
    suffix = ".mcap"
    batch_samples = True

    def __init__(self, path: str | os.PathLike[str], schema: LogSchema,
                 metadata: Mapping[str, Any] | None = None, *,
                 streams: Mapping[str, LogSchema] | None = None, flush_rows: int = 50,
                 compression: bool = True) -> None:
        super().__init__(path, schema, metadata, streams=streams, flush_rows=flush_rows)
        from mcap.data_stream import RecordBuilder
        from mcap.records import Channel, Header, Metadata, Schema

        self._RecordBuilder = RecordBuilder
        self._t0_ns = int(self.metadata.get("start_unix_us", 0)) * 1000
        self._compression, self._compress = _compressor() if compression else ("", None)
        self._names = schema.names
        self._stream_names = {name: s.names for name, s in self.streams.items()}
        self._schemas: list[Any] = []
        self._channels: list[Any] = []
        self._channel_of: dict[str, int] = {}
        for i, (sname, s, topic) in enumerate(
                [("mavsitl.State", schema, STATE_TOPIC)]
                + [(f"mavsitl.{k}", s, topic_of(k)) for k, s in self.streams.items()], start=1):
            self._schemas.append(Schema(id=i, name=sname, encoding="jsonschema",
                                        data=orjson.dumps(json_schema(sname, s))))
            self._channels.append(Channel(id=i, topic=topic, message_encoding="json", schema_id=i,
                                          metadata={}))
            self._channel_of[topic] = i
        self._state_id = 1
        self._rowbuf = np.zeros(self._flush_rows, schema.row_dtype)
        self._ri = 0
        self._stream_id = {k: self._channel_of[topic_of(k)] for k in self.streams}
        self._seq = dict.fromkeys(range(1, len(self._channels) + 1), 0)
        self._counts = dict.fromkeys(range(1, len(self._channels) + 1), 0)
        self._chunk = bytearray()
        self._index: dict[int, list[tuple[int, int]]] = {}
        self._chunk_t = [0, 0]
        self._t_start = self._t_end = None
        self._chunk_indexes: list[Any] = []
        self._metadata_indexes: list[Any] = []
        self._n_chunks = 0
        try:
            self._fh = open(self.path, "wb", buffering=0)
        except OSError as exc:
            raise ValueError(f"log file {str(path)!r}: {exc.strerror or exc}") from None
        self._pos = 0
        b = RecordBuilder()
        Header(profile="", library="mavsitl").write(b)
        for s in self._schemas:
            s.write(b)
        for c in self._channels:
            c.write(b)
        self._write(_MAGIC + b.end())
        self._Metadata = Metadata
        self._add_metadata("mavsitl", {"json": self.metadata_text()})

    # Writing ------------------------------------------------------------------------------------------

    def _write(self, data: bytes) -> None:
        view = memoryview(data)
        while view:
            k = self._fh.write(view)
            view = view[k:]
            self._pos += k

    def _add_metadata(self, name: str, data: dict[str, str]) -> None:
        from mcap.records import MetadataIndex

        b = self._RecordBuilder()
        self._Metadata(name=name, metadata=data).write(b)
        raw = b.end()
        self._metadata_indexes.append(MetadataIndex(offset=self._pos, length=len(raw), name=name))
        self._write(raw)

    def _message(self, channel: int, t_s: float, data: bytes) -> None:
        t = self._t0_ns + int(round(t_s * 1e9))
        chunk = self._chunk
        if not chunk:
            self._chunk_t = [t, t]
        elif t < self._chunk_t[0]:
            self._chunk_t[0] = t
        elif t > self._chunk_t[1]:
            self._chunk_t[1] = t
        idx = self._index.get(channel)
        if idx is None:
            idx = self._index[channel] = ([], [])
        idx[0].append(t)
        idx[1].append(len(chunk))
        seq = self._seq[channel]
        self._seq[channel] = seq + 1
        self._counts[channel] += 1
        chunk += _MSG.pack(0x05, _MSG_FIXED + len(data), channel, seq & 0xFFFFFFFF, t, t)
        chunk += data

    def add(self, values: tuple) -> None:
        self._check_open("add")
        # A copy into the rows' chunk (one C loop over the fields); the JSON of the chunk's rows is
        # made at the flush in one batch, as the samples' is: one pass of the encoder per second, not
        # an orjson call between two blocks of the simulation 50 times a second.
        i = self._ri
        if i == len(self._rowbuf):
            self._encode_rows()
            i = 0
        self._rowbuf[i] = values
        self._ri = i + 1
        self._row_added()

    def _encode_rows(self) -> None:
        k, self._ri = self._ri, 0
        if k:
            rows = self._rowbuf[:k]
            self._add_batch(self._state_id, self._names, [rows[name] for name in self._names])

    def add_sample(self, stream: str, values: tuple) -> None:
        ch = self._stream_id.get(stream)
        if ch is None:
            super().add_sample(stream, values)
        self._check_open("add_sample")
        self._message(ch, float(values[0]),  # type: ignore[arg-type]
                      orjson.dumps(dict(zip(self._stream_names[stream], values, strict=True)), option=_OPT))
        self.sample_counts[stream] += 1

    def add_samples(self, stream: str, columns: tuple) -> None:
        """k samples in one go: JSON per message (orjson), but times, record headers and index entries
        for the batch in numpy, and one append to the chunk."""
        ch = self._stream_id.get(stream)
        if ch is None:
            super().add_sample(stream, ())
        self._check_open("add_samples")
        names = self._stream_names[stream]
        if len(columns) != len(names):
            raise ValueError(f"log file {str(self.path)!r}: stream {stream!r}: expected {len(names)} "
                             f"columns, got {len(columns)}")
        self.sample_counts[stream] += self._add_batch(ch, names, columns)  # type: ignore[arg-type]

    def _add_batch(self, ch: int, names: tuple[str, ...], columns: Any) -> int:
        k = len(columns[0])
        if not k:
            return 0
        lists = [c.tolist() if isinstance(c, np.ndarray) else list(c) for c in columns]
        # One orjson call for the batch, cut between the objects: a message holds numbers, null and
        # flat arrays only (a Column is bool, int or float), so "},{" occurs only between two of them.
        # A third of the cost of one dumps per message.
        text = orjson.dumps([dict(zip(names, vals, strict=True)) for vals in zip(*lists, strict=True)])
        bodies = text[2:-2].split(b"},{")
        t = self._t0_ns + np.round(np.asarray(columns[0], dtype=np.float64) * 1e9).astype(np.int64)
        lens = np.fromiter(map(len, bodies), np.int64, k) + 2  # the braces
        head = np.zeros(k, _MSG_DTYPE)
        head["opcode"] = 0x05
        head["length"] = _MSG_FIXED + lens
        head["channel"] = ch
        seq0 = self._seq[ch]
        head["sequence"] = (seq0 + np.arange(k, dtype=np.int64)) & 0xFFFFFFFF
        head["log_time"] = t
        head["publish_time"] = t
        self._seq[ch] = seq0 + k
        self._counts[ch] += k
        chunk = self._chunk
        ends = np.cumsum(lens + _MSG.size)
        offsets = len(chunk) + ends - (lens + _MSG.size)
        t_min, t_max = int(t.min()), int(t.max())
        if not chunk:
            self._chunk_t = [t_min, t_max]
        else:
            self._chunk_t = [min(self._chunk_t[0], t_min), max(self._chunk_t[1], t_max)]
        idx = self._index.get(ch)
        if idx is None:
            idx = self._index[ch] = ([], [])
        idx[0].extend(t.tolist())
        idx[1].extend(offsets.tolist())
        rows = head.tobytes()
        size = _MSG.size
        chunk += b"".join([part for i, d in enumerate(bodies)
                           for part in (rows[i * size:(i + 1) * size], b"{", d, b"}")])
        return k

    def flush(self) -> None:
        """Write the chunk so far, with its message indexes (the part a SIGKILL cannot take back)."""
        self._encode_rows()
        if not self._chunk:
            return
        from mcap.records import Chunk, ChunkIndex, Opcode

        raw = bytes(self._chunk)
        data = self._compress(raw) if self._compress is not None else raw
        chunk = Chunk(compression=self._compression, data=data, message_start_time=self._chunk_t[0],
                      message_end_time=self._chunk_t[1], uncompressed_crc=zlib.crc32(raw),
                      uncompressed_size=len(raw))
        b = self._RecordBuilder()
        chunk.write(b)
        chunk_len = b.count
        offsets = {}
        start = self._pos
        parts = [b.end()]
        at = start + chunk_len
        for ch in sorted(self._index):
            offsets[ch] = at
            times, offs = self._index[ch]
            entries = np.empty((len(times), 2), "<u8")
            entries[:, 0] = times
            entries[:, 1] = offs
            # The MessageIndex record, packed in one go (its write() packs 16 bytes per message).
            body = struct.pack("<HI", ch, entries.nbytes) + entries.tobytes()
            parts.append(struct.pack("<BQ", Opcode.MESSAGE_INDEX, len(body)) + body)
            at += 9 + len(body)
        out = b"".join(parts)
        self._chunk_indexes.append(ChunkIndex(
            message_start_time=self._chunk_t[0], message_end_time=self._chunk_t[1],
            chunk_start_offset=start, chunk_length=chunk_len, message_index_offsets=offsets,
            message_index_length=len(out) - chunk_len, compression=self._compression,
            compressed_size=len(data), uncompressed_size=len(raw)))
        self._n_chunks += 1
        if self._t_start is None or self._chunk_t[0] < self._t_start:
            self._t_start = self._chunk_t[0]
        if self._t_end is None or self._chunk_t[1] > self._t_end:
            self._t_end = self._chunk_t[1]
        self._write(out)
        self._chunk = bytearray()
        self._index = {}

    def _finish(self) -> None:
        from mcap.records import DataEnd, Footer, Opcode, Statistics, SummaryOffset

        try:
            self.flush()
            # The metadata again, with what end_metadata added (the first record predates the run).
            self._add_metadata("mavsitl.end", {"json": self.metadata_text()})
            b = self._RecordBuilder()
            DataEnd(data_section_crc=0).write(b)
            self._write(b.end())
            summary_start = self._pos
            s = self._RecordBuilder()
            offsets = []

            def group(opcode: int, records: list) -> None:
                g0 = s.count
                for r in records:
                    r.write(s)
                offsets.append(SummaryOffset(group_opcode=opcode, group_start=summary_start + g0,
                                             group_length=s.count - g0))

            group(Opcode.SCHEMA, self._schemas)
            group(Opcode.CHANNEL, self._channels)
            group(Opcode.STATISTICS, [Statistics(
                attachment_count=0, channel_count=len(self._channels),
                channel_message_counts=dict(self._counts), chunk_count=self._n_chunks,
                message_count=sum(self._counts.values()), message_end_time=self._t_end or 0,
                message_start_time=self._t_start or 0, metadata_count=len(self._metadata_indexes),
                schema_count=len(self._schemas))])
            group(Opcode.CHUNK_INDEX, self._chunk_indexes)
            group(Opcode.METADATA_INDEX, self._metadata_indexes)
            offset_start = summary_start + s.count
            for o in offsets:
                o.write(s)
            summary = s.end()
            crc = zlib.crc32(summary)
            crc = zlib.crc32(struct.pack("<BQQQ", Opcode.FOOTER, 20, summary_start, offset_start), crc)
            f = self._RecordBuilder()
            Footer(summary_start=summary_start, summary_offset_start=offset_start, summary_crc=crc).write(f)
            self._write(summary + f.end() + _MAGIC)
        finally:
            self._fh.close()
