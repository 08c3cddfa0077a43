"""Reads an MCAP file with the PyPI `mcap` reader (Foxglove's) and prints what it holds as JSON:
per channel its topic, message encoding, schema name and encoding, and message count; the first and
last log time; and one decoded message per topic.

Every schema is checked as a JSON Schema document (draft 2020-12, the PyPI `jsonschema` package) and
every message is validated against its channel's schema twice: as embedded, and closed (each object
with `properties` gets `additionalProperties: false` and requires every property whose type does not
allow null), so a message with a field its schema does not describe, or without one it does, fails
as well as a message of the wrong type. A file that only looks right fails here, naming the topic,
the message and the field.

    python3 record/tests/read_mcap.py FILE.mcap
"""

import copy
import json
import sys

from jsonschema import Draft202012Validator
from mcap.reader import make_reader


def nullable(schema):
    types = schema.get("type")
    return "null" in (types if isinstance(types, list) else [types])


def close(node):
    """Closes every object schema under `node`, in place."""
    if isinstance(node, dict):
        properties = node.get("properties")
        if isinstance(properties, dict):
            node["additionalProperties"] = False
            node["required"] = sorted(k for k, v in properties.items() if not nullable(v))
        for value in node.values():
            close(value)
    elif isinstance(node, list):
        for value in node:
            close(value)


def validators(schema):
    """The embedded and the closed validator of a channel's schema record."""
    if schema.encoding != "jsonschema":
        raise SystemExit(f"schema {schema.name}: encoding {schema.encoding!r}, not jsonschema")
    document = json.loads(schema.data)
    Draft202012Validator.check_schema(document)
    strict = copy.deepcopy(document)
    close(strict)
    return [("embedded", Draft202012Validator(document)), ("closed", Draft202012Validator(strict))]


def validate(checks, topic, index, message):
    for form, validator in checks:
        errors = sorted(validator.iter_errors(message), key=lambda e: list(e.path))
        if errors:
            e = errors[0]
            field = "/".join(str(p) for p in e.path) or "(the message)"
            raise SystemExit(
                f"{topic} message {index} does not match its {form} schema at {field}: {e.message}"
            )


def main(path):
    channels = {}
    first = {}
    times = []
    checks = {}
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
            if schema.id not in checks:
                checks[schema.id] = validators(schema)
            validate(checks[schema.id], channel.topic, entry["count"], decoded)
            entry["validated"] = entry["count"]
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
