"""Reads an MCAP file with the PyPI `mcap` reader (Foxglove's) and prints what it holds as JSON:
per channel its topic, message encoding, schema name and encoding, and message count; the first and
last log time; and one decoded message per topic. Every message is parsed as JSON and every schema
as a JSON Schema document, so a file that only looks right fails here.

    python3 record/tests/read_mcap.py FILE.mcap
"""

import json
import sys

from mcap.reader import make_reader


def main(path):
    channels = {}
    first = {}
    times = []
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        if summary is None:
            raise SystemExit(f"{path}: no summary section (the writer did not finish the file)")
        for schema, channel, message in reader.iter_messages(log_time_order=True):
            entry = channels.setdefault(
                channel.topic,
                {
                    "topic": channel.topic,
                    "message_encoding": channel.message_encoding,
                    "schema": schema.name,
                    "schema_encoding": schema.encoding,
                    "schema_title": json.loads(schema.data)["title"],
                    "count": 0,
                },
            )
            entry["count"] += 1
            decoded = json.loads(message.data)
            first.setdefault(channel.topic, decoded)
            times.append(message.log_time)
        stats = summary.statistics
    for topic, message in first.items():
        # Images and grids: the payload's size, not the payload.
        if isinstance(message.get("data"), str):
            message["data"] = f"<{len(message['data'])} base64 characters>"
    print(
        json.dumps(
            {
                "channels": sorted(channels.values(), key=lambda c: c["topic"]),
                "message_count": stats.message_count if stats else None,
                "log_time_ordered": times == sorted(times),
                "first_log_time": min(times) if times else None,
                "last_log_time": max(times) if times else None,
                "first_message": first,
            },
            indent=1,
        )
    )


if __name__ == "__main__":
    main(sys.argv[1])
