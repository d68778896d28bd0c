"""Recovery of a truncated trial archive: every intact message rewritten into a valid MCAP
(the crash-safety argument: :mod:`telemetry.archive`)."""

from __future__ import annotations

import os
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mcap.exceptions import McapError
from mcap.records import Attachment, Channel, DataEnd, Footer, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import Writer

from telemetry.archive import ARCHIVE_CHUNK_SIZE_BYTES, NS_PER_S, RECOVERY_RECORD_LIMIT_BYTES, ArchiveRecoveryError


@dataclass(frozen=True)
class RecoveryReport:
    """What :func:`recover_archive` got back.

    Attributes:
        source, output: input and rewritten files.
        complete: the input's data section was read to its end (DataEnd record): no
            message was lost, though the summary section may have been cut.
        messages: messages rewritten; messages_by_topic: per topic.
        schemas, channels, attachments, metadata: records rewritten.
        first_log_time_ns, last_log_time_ns: range of rewritten messages [ns] (None if none).
        last_t_s: trial time of the last message, relative to the trial's ``start_time_ns``
            metadata [s] (None without it).
        consumed_bytes, source_bytes: bytes of the input read cleanly, and its size.
        stop_reason: why reading stopped early (the first bad record), None if complete.
    """

    source: Path
    output: Path
    complete: bool
    messages: int
    messages_by_topic: dict
    schemas: int
    channels: int
    attachments: int
    metadata: int
    first_log_time_ns: int | None
    last_log_time_ns: int | None
    last_t_s: float | None
    consumed_bytes: int
    source_bytes: int
    stop_reason: str | None

    def to_dict(self) -> dict:
        d = dict(self.__dict__)
        d["source"], d["output"] = str(self.source), str(self.output)
        return d


class _CorruptRecord(Exception):
    """A record refers to a schema or channel that was never read (internal to recovery)."""


def _read_errors() -> tuple[type[BaseException], ...]:
    """What reading a damaged MCAP raises: truncation (EndOfFile, an McapError; struct.error),
    CRC mismatch (CRCValidationError, a ValueError), garbage (UnicodeDecodeError, zstd errors)."""
    errs: list[type[BaseException]] = [McapError, struct.error, ValueError, EOFError, _CorruptRecord]
    try:
        import zstandard

        errs.append(zstandard.ZstdError)
    except ImportError:  # zstd chunks then fail with UnsupportedCompressionError (an McapError)
        pass
    return tuple(errs)


def recover_archive(path: str | Path, out_path: str | Path | None = None) -> RecoveryReport:
    """Rewrite a (possibly truncated) MCAP file into a valid one with every intact message.

    Reads records in file order with mcap's streaming reader (CRCs checked) and stops at
    the first record that cannot be read: a chunk is atomic, so the chunk in progress at
    a crash is lost and every earlier one is kept. Schemas, channels, metadata and
    attachments read before that point are kept too.

    Args:
        path: the damaged file.
        out_path: where to write; default ``<stem>.recovered.mcap`` beside ``path``.
    Returns:
        a :class:`RecoveryReport` with the counts.
    Raises:
        FileNotFoundError: ``path`` does not exist.
        ArchiveRecoveryError: not an MCAP file, or ``out_path`` is ``path``.
    """
    src = Path(path)
    if not src.is_file():
        raise FileNotFoundError(f"no archive at {src}")
    out = Path(out_path) if out_path is not None else src.with_name(src.stem + ".recovered.mcap")
    if out.resolve() == src.resolve():
        raise ArchiveRecoveryError(src, f"output {out} is the input file")
    errors = _read_errors()
    source_bytes = src.stat().st_size
    tmp = out.with_name(out.name + ".tmp")
    out.parent.mkdir(parents=True, exist_ok=True)
    schemas: dict[int, Schema] = {}
    new_schema: dict[int, int] = {}
    channels: dict[int, int] = {}
    topics: dict[int, str] = {}
    by_topic: dict[str, int] = {}
    n_msg = n_att = n_meta = 0
    first_ns = last_ns = None
    start_ns: int | None = None
    complete = False
    stop_reason: str | None = None
    consumed = 0
    with open(src, "rb") as f, open(tmp, "wb") as g:
        reader = StreamReader(f, validate_crcs=True, record_size_limit=RECOVERY_RECORD_LIMIT_BYTES)
        records = reader.records
        try:
            first = next(records)
        except StopIteration:
            first = None
        except errors as exc:
            g.close()
            tmp.unlink(missing_ok=True)
            raise ArchiveRecoveryError(src, f"not an MCAP file ({type(exc).__name__}: {exc})") from exc
        profile, library = (first.profile, first.library) if isinstance(first, Header) else ("", "")
        writer = Writer(g, chunk_size=ARCHIVE_CHUNK_SIZE_BYTES)
        writer.start(profile=profile, library=library or "g1reach recover_archive")
        consumed = f.tell()

        def handle(rec: Any) -> None:
            nonlocal n_msg, n_att, n_meta, first_ns, last_ns, start_ns, complete
            if isinstance(rec, Schema):
                schemas[rec.id] = rec
            elif isinstance(rec, Channel):
                if rec.id in channels:
                    return
                sid = 0
                if rec.schema_id:
                    if rec.schema_id not in schemas:
                        raise _CorruptRecord(f"channel {rec.topic} refers to unknown schema {rec.schema_id}")
                    if rec.schema_id not in new_schema:
                        s = schemas[rec.schema_id]
                        new_schema[rec.schema_id] = writer.register_schema(s.name, s.encoding, s.data)
                    sid = new_schema[rec.schema_id]
                channels[rec.id] = writer.register_channel(rec.topic, rec.message_encoding, sid, dict(rec.metadata))
                topics[rec.id] = rec.topic
            elif isinstance(rec, Message):
                if rec.channel_id not in channels:
                    raise _CorruptRecord(f"message on unknown channel {rec.channel_id}")
                writer.add_message(channels[rec.channel_id], rec.log_time, rec.data, rec.publish_time, rec.sequence)
                n_msg += 1
                topic = topics[rec.channel_id]
                by_topic[topic] = by_topic.get(topic, 0) + 1
                first_ns = rec.log_time if first_ns is None else min(first_ns, rec.log_time)
                last_ns = rec.log_time if last_ns is None else max(last_ns, rec.log_time)
            elif isinstance(rec, Metadata):
                writer.add_metadata(rec.name, dict(rec.metadata))
                n_meta += 1
                if rec.name == "trial" and rec.metadata.get("start_time_ns", "").isdigit():
                    start_ns = int(rec.metadata["start_time_ns"])
            elif isinstance(rec, Attachment):
                writer.add_attachment(rec.create_time, rec.log_time, rec.name, rec.media_type, rec.data)
                n_att += 1
            elif isinstance(rec, (DataEnd, Footer)):
                complete = True
            # chunk/message/attachment/metadata indexes, statistics, summary offsets: rebuilt by the writer

        rec = first if (first is not None and not isinstance(first, Header)) else None
        while True:
            try:
                if rec is None:
                    rec = next(records)
                handle(rec)  # writing errors (OSError) propagate; only reading errors stop recovery
            except StopIteration:
                break
            except errors as exc:
                stop_reason = (f"{type(exc).__name__} after byte {consumed}: {exc}" if str(exc)
                               else f"{type(exc).__name__} after byte {consumed} (truncated record)")
                break
            consumed = f.tell()
            rec = None
        writer.finish()
    os.replace(tmp, out)
    last_t = (last_ns - start_ns) / NS_PER_S if (last_ns is not None and start_ns is not None) else None
    return RecoveryReport(src, out, complete, n_msg, by_topic, len(new_schema), len(channels), n_att, n_meta,
                          first_ns, last_ns, last_t, min(consumed, source_bytes), source_bytes, stop_reason)
