"""Episode logs: protobuf MCAP, crash-safe, and a reader that tolerates a cut-off file.

The replay writes and preloads them; `d2sr inspect` and `d2sr replay-log` read them.

Every accepted episode is one MCAP message on the topic of its episode key, schema
`d2sr.v1.Episode` from the .proto descriptors (Foxglove and the `mcap` CLI read it), with
`stored_phase` set to the phase it is stored with at insertion. Chunks are small and flushed at
least every `flush_interval_s`, so after kill -9 every chunk written so far is readable: a file
without footer yields all complete chunks, then ends (docs/design.md §9).

An existing file is never overwritten: `PATH` taken -> `stem-1.suffix`, `stem-2.suffix`, ...
(the first free name; see `free_path`).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO, NamedTuple

from mcap.exceptions import McapError
from mcap.records import Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer
from mcap_protobuf.schema import register_schema

from d2sr.core.python_logging import one_line
from d2sr.v1.episode_pb2 import Episode

log = logging.getLogger(__name__)

EPISODE_SCHEMA = Episode.DESCRIPTOR.full_name
PROVENANCE_METADATA = "d2sr.provenance"
"""Name of the metadata record with what made the log: the run, its start, the code, the machine."""
CONFIG_METADATA = "d2sr.config"
"""Metadata record of the settings a log was written under: `replay` (the replay's own,
YAML) and, where the log lies in a run directory, `config.yaml` (the run's, as that start wrote it)."""
PLUGINS_METADATA = "d2sr.plugins"
"""Metadata record of the plug-ins the log's rewards came from (absent without any): for the dense
reward `dense_reward` (as given), `dense_reward.plugin` (MODULE:NAME), `.package` and `.version`."""


def free_path(path: Path) -> Path:
    """`path` if nothing is there, else the first free `stem-N.suffix` beside it."""
    path = Path(path)
    if not path.exists():
        return path
    n = 1
    while True:
        candidate = path.with_name(f"{path.stem}-{n}{path.suffix}")
        if not candidate.exists():
            return candidate
        n += 1


class EpisodeLog:
    """Appends episodes to a new MCAP file (opened exclusively: never clobbers one)."""

    def __init__(self, path: Path, *, flush_interval_s: float = 0.5, chunk_size: int = 256 * 1024) -> None:
        requested = Path(path)
        self.path = free_path(requested)
        if self.path != requested:
            log.warning("record: %s exists; recording to %s instead", requested, self.path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file: BinaryIO = open(self.path, "xb")  # noqa: SIM115 - closed in close()
        self._writer = Writer(self._file, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._writer.start(profile="", library="d2sr-replay")
        self._schema_id = register_schema(self._writer, Episode)
        self._channels: dict[str, int] = {}
        self._flush_interval_s = flush_interval_s
        self._last_flush = time.monotonic()
        self._pending = 0
        self.written = 0

    def write(self, topic: str, episode: Episode, log_time_ns: int | None = None) -> None:
        channel = self._channels.get(topic)
        if channel is None:
            channel = self._writer.register_channel(topic=topic, message_encoding="protobuf", schema_id=self._schema_id)
            self._channels[topic] = channel
        now = time.time_ns() if log_time_ns is None else log_time_ns
        publish = int(episode.collected_unix_s * 1e9) if episode.collected_unix_s > 0 else now
        self._writer.add_message(
            channel_id=channel, log_time=now, data=episode.SerializeToString(), publish_time=publish, sequence=0
        )
        self._pending += 1
        self.written += 1
        self.maybe_flush()

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        """An MCAP metadata record (e.g. PROVENANCE_METADATA), flushed to the file at once."""
        self._writer.add_metadata(name, data)
        self.flush()

    def maybe_flush(self) -> None:
        """Flush when messages wait and the interval has passed (call it periodically too)."""
        if self._pending and time.monotonic() - self._last_flush >= self._flush_interval_s:
            self.flush()

    def flush(self) -> None:
        self._writer.flush()  # finishes the chunk in hand and flushes the file object
        self._pending = 0
        self._last_flush = time.monotonic()

    def close(self) -> None:
        self._writer.finish()
        self._file.close()


@dataclass
class LoadResult:
    path: Path
    episodes: int = 0
    truncated: str | None = None
    """Why reading stopped before the file's footer (None: the file was complete)."""
    skipped: dict[str, int] = field(default_factory=dict)
    """Messages that are not d2sr episodes, by reason."""


class LoggedEpisode(NamedTuple):
    topic: str
    data: bytes
    """The serialized Episode."""
    log_time_ns: int


def read_episodes(path: Path, result: LoadResult | None = None) -> Iterator[LoggedEpisode]:
    """Every complete episode message of an MCAP log, in file order.

    A file cut off mid-record (kill -9) or damaged after some point ends the iteration there;
    the reason is put in `result.truncated`.
    """
    result = result if result is not None else LoadResult(Path(path))
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    complete = False
    with open(path, "rb") as stream:
        reader = StreamReader(stream, record_size_limit=1 << 30)
        try:
            for record in reader.records:
                if isinstance(record, Schema):
                    schemas[record.id] = record
                elif isinstance(record, Channel):
                    channels[record.id] = record
                elif isinstance(record, Message):
                    channel = channels.get(record.channel_id)
                    schema = schemas.get(channel.schema_id) if channel is not None else None
                    if schema is None or schema.name != EPISODE_SCHEMA or schema.encoding != "protobuf":
                        result.skipped["not_an_episode"] = result.skipped.get("not_an_episode", 0) + 1
                        continue
                    result.episodes += 1
                    yield LoggedEpisode(channel.topic, record.data, record.log_time)
            complete = True
        except (McapError, EOFError, ValueError, OSError) as err:
            result.truncated = one_line(err) if str(err) else type(err).__name__
        except Exception as err:  # a damaged chunk can fail inside zstd or struct
            result.truncated = one_line(err)
    if not complete and result.truncated is None:
        result.truncated = "unknown"


def read_metadata(path: Path) -> dict[str, dict[str, str]]:
    """The metadata records of an MCAP log by name (a cut-off file: those before the cut)."""
    found: dict[str, dict[str, str]] = {}
    with open(path, "rb") as f:
        try:
            for record in StreamReader(f, record_size_limit=1 << 30).records:
                if isinstance(record, Metadata):
                    found[record.name] = dict(record.metadata)
        except Exception as err:  # a cut-off or damaged file: what came before the damage
            log.debug("%s: metadata read stopped: %s", path, err)
    return found
