"""Independent reader check of a real `lab run` log with Python's `mcap`.

Usage: check_lab_log.py LOG.mcap EXPORTED.json.mcap|- EXPECTED.json

EXPECTED.json (written by tests/tests/recorder_lab.rs):
  {"run": "<namespace>", "config": "<config.toml text>" | null,
   "channels": {"<topic suffix after pilco/<run>/>": N, ...},
   "schemas": {"<topic suffix>": "pilco.RolloutMsg.v1", ...},
   "recording_end": true | false (false for a recovered file)}

Checks: the file reads with CRC validation; its summary is present, with
statistics whose per-channel counts equal EXPECTED's channels exactly (and
iter_messages agrees); every channel has its schema record (encoding
jsonschema, valid JSON) and the bincode message encoding; the metadata
records pilco.recording (run), pilco.experiment (the config text) and,
unless recording_end is false, pilco.recording.end (nothing dropped) are
there. With an export: every
message decodes with Python's json module, and the export holds as many
messages per channel as the log. Exits non-zero on any mismatch.
"""

import json
import sys
from collections import Counter

from mcap.reader import make_reader


def fail(msg):
    print(f"FAIL: {msg}", file=sys.stderr)
    sys.exit(1)


def check(cond, msg):
    if not cond:
        fail(msg)


def suffix(topic, run):
    prefix = f"pilco/{run}/"
    check(topic.startswith(prefix), f"topic {topic} outside the run {run}")
    return topic[len(prefix):]


def main():
    log, exported, expected_path = sys.argv[1:4]
    with open(expected_path) as f:
        expected = json.load(f)
    run = expected["run"]

    with open(log, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        check(reader.get_header().profile == "pilco", "profile")
        summary = reader.get_summary()
        check(summary is not None, "no summary")
        check(summary.statistics is not None, "no statistics")
        counts = Counter()
        for cid, n in summary.statistics.channel_message_counts.items():
            counts[suffix(summary.channels[cid].topic, run)] += n
        check(dict(counts) == expected["channels"],
              f"summary counts {dict(counts)} != published {expected['channels']}")
        for ch in summary.channels.values():
            name = suffix(ch.topic, run)
            check(ch.message_encoding == "bincode", f"{name}: encoding {ch.message_encoding}")
            check(ch.schema_id != 0, f"{name}: no schema")
            schema = summary.schemas[ch.schema_id]
            want = expected["schemas"].get(name)
            check(want is None or schema.name == want, f"{name}: schema {schema.name} != {want}")
            check(schema.encoding == "jsonschema", f"{schema.name}: {schema.encoding}")
            check(json.loads(schema.data)["title"] == schema.name, f"{schema.name}: title")
        seen = Counter()
        for _schema, channel, _message in reader.iter_messages():
            seen[suffix(channel.topic, run)] += 1
        check(seen == counts, f"iter_messages {dict(seen)} != summary {dict(counts)}")
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        check(meta.get("pilco.recording", {}).get("run") == run, "pilco.recording run")
        if expected.get("config") is not None:
            check(meta.get("pilco.experiment", {}).get("content") == expected["config"],
                  "pilco.experiment is not the run's config.toml")
        if expected.get("recording_end", True):
            end = meta.get("pilco.recording.end")
            check(end is not None, "no pilco.recording.end")
            check(end.get("dropped") == "0", f"dropped {end.get('dropped')}")

    n = 0
    if exported != "-":
        with open(exported, "rb") as f:
            reader = make_reader(f, validate_crcs=True)
            per = Counter()
            for _schema, channel, message in reader.iter_messages():
                check(channel.message_encoding == "json", f"{channel.topic}: {channel.message_encoding}")
                json.loads(message.data)
                per[suffix(channel.topic, run)] += 1
                n += 1
            check(per == counts, f"JSON export counts {dict(per)} != {dict(counts)}")
    print(f"ok: {sum(counts.values())} messages on {len(counts)} channels, {n} JSON messages")


if __name__ == "__main__":
    main()
