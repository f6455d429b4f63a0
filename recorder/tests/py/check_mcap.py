"""Independent reader check: Python's `mcap` package reads our files.

Usage: check_mcap.py RECORDED.mcap EXPORTED.json.mcap EXPECTED.json

EXPECTED.json (written by recorder/tests/python.rs):
  {"run": "...", "channels": {"<topic>": {"count": N, "message_encoding": "...",
   "schema": "pilco.StateMsg.v1" | null}}, "states": [[episode, step, t_secs, [x...]], ...]}

Checks: the summary (statistics, per-channel counts, schemas with encoding
jsonschema and valid JSON Schema text), every message read by
iter_messages, the metadata records, the bincode StateMsg payloads decoded
with `struct` against the expected values, and that every message of the
JSON export decodes with Python's json and validates against its channel's
schema (with `jsonschema`, required), and every schema record is the committed
docs/schemas/<name>.json. Exits non-zero on any mismatch.
"""

import json
from pathlib import Path
import struct
import sys
from collections import Counter

from mcap.reader import make_reader


def fail(msg):
    print(f"FAIL: {msg}", file=sys.stderr)
    sys.exit(1)


def check(cond, msg):
    if not cond:
        fail(msg)


def decode_state(data):
    # StateMsg: episode u64 | step u32 | t_secs f64 | len(x) u64 | x: len x f64
    episode, step, t_secs, n = struct.unpack_from("<QIdQ", data)
    x = list(struct.unpack_from(f"<{n}d", data, 28))
    check(len(data) == 28 + 8 * n, "trailing bytes in a StateMsg")
    return [episode, step, t_secs, x]


def main():
    recorded, exported, expected_path = sys.argv[1:4]
    with open(expected_path) as f:
        expected = json.load(f)

    with open(recorded, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        header = reader.get_header()
        check(header.profile == "pilco", f"profile {header.profile!r}")
        summary = reader.get_summary()
        check(summary is not None, "no summary")
        stats = summary.statistics
        total = sum(c["count"] for c in expected["channels"].values())
        check(stats.message_count == total, f"message_count {stats.message_count} != {total}")
        by_topic = Counter()
        for cid, n in stats.channel_message_counts.items():
            by_topic[summary.channels[cid].topic] += n
        for topic, want in expected["channels"].items():
            check(by_topic[topic] == want["count"], f"{topic}: {by_topic[topic]} != {want['count']}")
        for ch in summary.channels.values():
            want = expected["channels"][ch.topic]
            check(ch.message_encoding == want["message_encoding"], f"{ch.topic}: {ch.message_encoding}")
            if want["schema"] is None:
                check(ch.schema_id == 0, f"{ch.topic} has a schema")
            else:
                schema = summary.schemas[ch.schema_id]
                check(schema.name == want["schema"], f"{ch.topic}: schema {schema.name}")
                check(schema.encoding == "jsonschema", f"{schema.name}: {schema.encoding}")
                check(json.loads(schema.data)["title"] == schema.name, f"{schema.name} title")
            check("zenoh.encoding" in ch.metadata, f"{ch.topic}: no zenoh.encoding")

        counted = Counter()
        states = []
        for schema, channel, message in reader.iter_messages():
            counted[channel.topic] += 1
            if channel.topic.endswith("/state"):
                states.append(decode_state(message.data))
        check(counted == by_topic, f"iter_messages counts {dict(counted)} != summary {dict(by_topic)}")
        check(states == expected["states"], "bincode StateMsg payloads differ")
        names = {m.name: m.metadata for m in reader.iter_metadata()}
        check(names["pilco.recording"]["run"] == expected["run"], "pilco.recording run")
        check(names["pilco.recording.end"]["dropped"] == "0", "drops recorded")

    # Required: a missing validator fails the check, it never skips it.
    import jsonschema

    # The schema records are the committed docs/schemas (what bridge
    # authors read), which bus/tests/docs.rs keeps equal to the Rust types.
    schemas_dir = Path(__file__).resolve().parents[3] / "docs" / "schemas"

    with open(exported, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        n = 0
        for schema, channel, message in reader.iter_messages():
            check(channel.message_encoding == "json", f"{channel.topic}: {channel.message_encoding}")
            value = json.loads(message.data)
            if schema is not None:
                record = json.loads(schema.data)
                committed = schemas_dir / f"{schema.name}.json"
                check(committed.is_file(), f"{schema.name}: no {committed}")
                check(record == json.loads(committed.read_text()),
                      f"{schema.name}: the log's schema record is not {committed}")
                jsonschema.validate(value, record)
            n += 1
        exported_total = sum(
            c["count"] for c in expected["channels"].values() if c["schema"] is not None
        )
        check(n == exported_total, f"JSON export has {n} messages, want {exported_total}")
    print(f"ok: {total} messages, {len(expected['channels'])} channels, {n} JSON messages")


if __name__ == "__main__":
    main()
