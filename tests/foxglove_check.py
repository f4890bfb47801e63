"""What Foxglove needs of a recording, checked with the Foxglove team's own code: the
``mcap`` package's reader, and the Foxglove SDK's own MCAP writer as the reference for how
a JSON channel is declared. Used by the recorder's tests."""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

import foxglove
import jsonschema
from mcap.reader import make_reader

from afm_core import foxglove_views as views
from afm_core import keys


def sdk_declaration(tmp: Path, topic: str, cls: type[views.View]) -> tuple[str, str, str, dict]:
    """(schema name, schema encoding, message encoding, schema) of a channel of ``cls``
    as the Foxglove SDK itself writes it to MCAP."""
    ctx = foxglove.Context()
    path = tmp / f"sdk-{cls.SCHEMA}.mcap"
    writer = foxglove.open_mcap(path, allow_overwrite=True, context=ctx)
    foxglove.Channel(topic, schema=cls.json_schema(), context=ctx).log(b"{}", log_time=1)
    writer.close()
    with open(path, "rb") as f:
        ((schema, channel, _),) = make_reader(f).iter_messages()
    return schema.name, schema.encoding, channel.message_encoding, json.loads(schema.data)


def foxglove_readable(path: Path, tmp: Path) -> Counter[str]:
    """Check every channel of ``path`` is one Foxglove shows: JSON with its JSON Schema
    (every message valid against it), or a binary frame beside which a view of it lies.
    Views are declared as the SDK declares them. Returns the messages per topic."""
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        topics = {c.topic: c for c in summary.channels.values()}
        validators = {}
        counts: Counter[str] = Counter()
        for schema, channel, msg in reader.iter_messages():
            counts[channel.topic] += 1
            if schema.encoding == "jsonschema":
                assert channel.message_encoding == "json", channel.topic
                v = validators.get(schema.id)
                if v is None:
                    v = validators[schema.id] = jsonschema.Draft202012Validator(
                        json.loads(schema.data)
                    )
                v.validate(json.loads(msg.data))
    for topic, channel in topics.items():
        schema = summary.schemas[channel.schema_id]
        if views.is_view_topic(topic):
            cls = views.BY_SCHEMA[schema.name]
            name, enc, msg_enc, js = sdk_declaration(tmp, topic, cls)
            assert (schema.name, schema.encoding, channel.message_encoding) == (name, enc, msg_enc)
            assert json.loads(schema.data) == js, topic
        elif schema.encoding != "jsonschema":  # a binary frame: its view must be there
            instrument, name = keys.name_of(topic)
            view = views.view_topic(instrument, name)
            assert counts[view] > 0, f"{topic} has no view {view} in {sorted(counts)}"
    return counts
