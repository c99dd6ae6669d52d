"""Reading lapclip MCAP logs, also after an interrupted run, and repairing them (writer: mcap_log.py).

:func:`iter_log` decodes the messages in file order with mcap's non-seeking reader, which needs no
summary, so the file of a killed run is read up to its last complete record and the truncation is
reported, not raised. :func:`repair_log` rewrites such a file as a complete, indexed one.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)


class _JsonDecoderFactory:
    """mcap DecoderFactory for the log's JSON channels."""

    def decoder_for(self, message_encoding, schema):
        if message_encoding != "json":
            return None
        return lambda data: json.loads(data)


@dataclass
class LogMessage:
    """One decoded message: topic, schema name, log/publish time (ns), sequence and the decoded value
    (a protobuf message for Foxglove channels, a dict for JSON channels)."""

    topic: str
    schema_name: str
    log_time_ns: int
    publish_time_ns: int
    sequence: int
    value: Any


@dataclass
class LogReadResult:
    """What ``iter_log`` found besides the messages: ``truncated`` when the file ended before its footer
    (an interrupted run), ``error`` the reader's message then."""

    truncated: bool = False
    error: str = ""
    topics: set = field(default_factory=set)


def iter_log(path: str | Path, topics: Iterable[str] | None = None,
             result: LogReadResult | None = None) -> Iterator[LogMessage]:
    """Decode the messages of an MCAP log in file order, tolerating a truncated file.

    Uses mcap's non-seeking reader, which needs no summary, so an interrupted run's file is read up to its
    last complete record; the truncation is then recorded in ``result`` (if given) and logged, not raised.

    Raises:
        FileNotFoundError: no such file. ``ValueError``: not an MCAP file.
    """
    import struct

    from mcap.exceptions import EndOfFile, InvalidMagic, McapError
    from mcap.reader import NonSeekingReader
    from mcap_protobuf.decoder import DecoderFactory

    path = Path(path)
    result = result if result is not None else LogReadResult()
    topics = None if topics is None else list(topics)
    if path.stat().st_size < 8:  # not even the magic: a run killed at once
        result.truncated, result.error = True, "file shorter than the MCAP magic"
        return
    with open(path, "rb") as f:
        reader = NonSeekingReader(f, decoder_factories=[DecoderFactory(), _JsonDecoderFactory()])
        try:
            for schema, channel, message, value in reader.iter_decoded_messages(topics=topics,
                                                                                  log_time_order=False):
                result.topics.add(channel.topic)
                yield LogMessage(channel.topic, schema.name if schema else "", message.log_time,
                                 message.publish_time, message.sequence, value)
        except InvalidMagic as e:
            raise ValueError(f"{path} is not an MCAP file ({e})") from None
        except (EndOfFile, McapError, EOFError, struct.error) as e:
            result.truncated = True
            result.error = f"{type(e).__name__}: {e}"
            log.warning("MCAP log %s ends early (interrupted run?): %s", path, result.error)


MCAP_MAGIC = b"\x89MCAP0\r\n"


def is_mcap(path: str | Path) -> bool:
    """Whether ``path`` starts with the MCAP magic."""
    with open(path, "rb") as f:
        return f.read(len(MCAP_MAGIC)) == MCAP_MAGIC


def log_is_complete(path: str | Path) -> bool:
    """Whether an MCAP file ends with its footer and magic and has a summary an indexed reader can use."""
    from mcap.reader import make_reader

    path = Path(path)
    if path.stat().st_size < 2 * len(MCAP_MAGIC) or not is_mcap(path):
        return False
    with open(path, "rb") as f:
        f.seek(-len(MCAP_MAGIC), 2)
        if f.read() != MCAP_MAGIC:
            return False
        f.seek(0)
        try:
            return make_reader(f).get_summary() is not None
        except Exception:  # noqa: BLE001 - any reader error: not complete
            return False


def repair_log(src: str | Path, dst: str | Path | None = None) -> dict:
    """Rewrite an interrupted (e.g. SIGKILLed) MCAP log as a complete, indexed file.

    A killed run leaves chunks but no summary: only streaming readers can read it. This copies every
    complete message (schemas, channels, times and sequence numbers unchanged) into a new file with a
    summary and indexes, written atomically to ``dst`` (default: ``src`` itself, replaced once the copy
    is complete; the original bytes are never lost half-way).

    Returns:
        {"messages", "channels", "truncated", "error"}.
    Raises:
        FileNotFoundError, ValueError (not an MCAP file).
    """
    import os
    import struct

    from mcap.exceptions import EndOfFile, InvalidMagic, McapError
    from mcap.reader import NonSeekingReader
    from mcap.writer import CompressionType, Writer

    src = Path(src)
    dst = Path(dst) if dst is not None else src
    if not src.is_file():
        raise FileNotFoundError(f"{src}: no such file")
    if not is_mcap(src):   # a file without the magic is not ours to replace, however short
        raise ValueError(f"{src} is not an MCAP file (it does not start with the MCAP magic)")
    if log_is_complete(src):   # nothing to repair: the file is left as it is
        if dst != src:
            import shutil

            shutil.copyfile(src, dst)
        return {"messages": None, "channels": None, "truncated": False, "error": "", "complete": True}
    tmp = dst.with_name(f".{dst.name}.repair-tmp")
    n, truncated, error = 0, False, ""
    schemas, channels = {}, {}
    with open(src, "rb") as f, open(tmp, "wb") as out:
        writer = Writer(out, compression=CompressionType.ZSTD)
        writer.start(profile="", library="lapclip repair_log")
        reader = NonSeekingReader(f)
        try:
            for schema, channel, message in reader.iter_messages(log_time_order=False):
                if schema is not None and schema.id not in schemas:
                    schemas[schema.id] = writer.register_schema(schema.name, schema.encoding, schema.data)
                if channel.id not in channels:
                    channels[channel.id] = writer.register_channel(
                        channel.topic, channel.message_encoding, schemas.get(channel.schema_id, 0),
                        dict(channel.metadata))
                writer.add_message(channels[channel.id], message.log_time, message.data, message.publish_time,
                                   message.sequence)
                n += 1
        except InvalidMagic as e:
            out.close()
            tmp.unlink(missing_ok=True)
            raise ValueError(f"{src} is not an MCAP file ({e})") from None
        except (EndOfFile, McapError, EOFError, struct.error) as e:
            truncated, error = True, f"{type(e).__name__}: {e}"
        writer.finish()
    os.replace(tmp, dst)
    return {"messages": n, "channels": len(channels), "truncated": truncated, "error": error, "complete": False}
