"""MCAP in and out: the only package that imports mcap.

A recording is MCAP with one channel per key (topic = the Zenoh key, e.g.
``afm/sim0/raw``) and one schema per message type:

- JSON messages (run start/stop, truth, status): schema encoding ``jsonschema`` with
  the model's JSON Schema, message encoding ``json``; Foxglove reads them as they are.
- Binary frames (raw chunks, period scalars, period windows): schema encoding
  ``afm.binary-frame`` (ours, not in the MCAP registry), whose data is the frame layout
  in words followed by the header's JSON Schema; message encoding ``afm.binary-frame``.
  ``afm_core.messages.decode`` reads them.
- Views (``afm_core.foxglove_views``: the deflection envelope, frequency response, mode
  flags and orbits the live Foxglove bridge shows), written by the recorder beside the
  binary topics they are made of, on the bridge's own topics (``/afm/sim0/raw/envelope``:
  "/" first, never a Zenoh key, so ``afm replay`` leaves them): JSON with their JSON
  Schema, so every recorded stream can be looked at in Foxglove.
- A payload that is not a message of ours is still recorded, bytes as received, on a
  channel of its key with no schema (schema id 0, encoding ``application/octet-stream``).

Every message keeps its bytes as received. log_time is the receive time (ns since the
epoch), publish_time the message's own ``t_ns``, sequence its ``seq`` (mod 2^32).

Why a writer of our own on mcap's record classes rather than ``mcap.writer.Writer``: the
library's writer compresses every chunk the same way and copies each payload three
times into its chunk buffer. Here raw chunks and everything else go to separate chunks
with their own compression (raw uncompressed by default: zstd does 146 MB/s for a 1.23
ratio on noisy int16, MEASUREMENTS.md §3; JSON zstd), and an uncompressed chunk is
written with ``os.writev`` straight from the received payloads. Every chunk goes to the
file descriptor as soon as it closes (no user-space buffer), so a SIGKILL loses at most
the chunks still open: at most ``chunk_bytes`` or ``max_chunk_s`` of each kind.
``recover`` salvages every complete record of a file without a footer.

A write error (a full disk) leaves a file that is still whole up to its last complete
record: each ``os.writev`` of records either reaches the file or does not count (``pos``
moves only past whole records, a chunk and its message index go in one write), so
``McapFile.salvage`` cuts off a torn write and finishes the file with what it holds.

Its modules, one job each: ``format`` (encodings, schemas, ``peek``), ``writer``
(``McapFile``, ``Recording``), ``reader`` (``read_messages``, ``scan``, checks),
``recover``, ``stats`` (``summarize``, ``SeqTrack``). Import the package: its names are
these modules' public ones.
"""

from mcap.exceptions import McapError

from afm_core.streams import RESYNC_AFTER
from replay.mcap_io.format import (
    COMPRESSIONS,
    FRAME_ENCODING,
    JSON_ENCODING,
    MAGIC,
    OPAQUE_ENCODING,
    PROFILE,
    Compression,
    Peek,
    kind_of,
    peek,
    schema_for,
)
from replay.mcap_io.reader import (
    Record,
    Scan,
    check_finished,
    is_finished,
    last_seqs,
    read_messages,
    scan,
    topics_of,
)
from replay.mcap_io.recover import RecoverReport, recover
from replay.mcap_io.stats import SEQ_COUNTS, SEQ_JUMP_MAX, SeqTrack, raw_every, summarize
from replay.mcap_io.writer import (
    ABANDONED_SUFFIX,
    DEFAULT_POLICIES,
    ChunkPolicy,
    McapFile,
    Recording,
    RotationPolicy,
)

__all__ = [
    "ABANDONED_SUFFIX",
    "COMPRESSIONS",
    "DEFAULT_POLICIES",
    "FRAME_ENCODING",
    "JSON_ENCODING",
    "MAGIC",
    "OPAQUE_ENCODING",
    "PROFILE",
    "RESYNC_AFTER",
    "SEQ_COUNTS",
    "SEQ_JUMP_MAX",
    "ChunkPolicy",
    "Compression",
    "McapError",
    "McapFile",
    "Peek",
    "Record",
    "Recording",
    "RecoverReport",
    "RotationPolicy",
    "Scan",
    "SeqTrack",
    "check_finished",
    "is_finished",
    "kind_of",
    "last_seqs",
    "peek",
    "raw_every",
    "read_messages",
    "recover",
    "scan",
    "schema_for",
    "summarize",
    "topics_of",
]
