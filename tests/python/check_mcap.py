"""Reads a wavecrab recording with the `mcap` package (an MCAP reader independent of ours)
and checks every message against its channel's JSON schema.

Usage: python3 check_mcap.py FILE
Prints a JSON object {"topics": {topic: messages}, "messages": n} and exits 0, or names the
first message that does not decode or validate and exits 1.
"""

import json
import sys

try:
    import jsonschema
    from mcap.reader import make_reader
except ImportError as e:  # pragma: no cover - a setup problem, said plainly
    sys.exit(f"{e}: install the test requirements: python3 -m pip install -r tests/python/requirements.txt")


def main(path: str) -> int:
    validators = {}
    counts = {}
    total = 0
    with open(path, "rb") as f:
        reader = make_reader(f)
        for schema, channel, message in reader.iter_messages():
            if channel.message_encoding != "json":
                print(f"{channel.topic}: message encoding {channel.message_encoding!r}, expected 'json'")
                return 1
            if schema is None or schema.encoding != "jsonschema":
                print(f"{channel.topic}: no JSON schema")
                return 1
            v = validators.get(schema.id)
            if v is None:
                s = json.loads(schema.data)
                cls = jsonschema.validators.validator_for(s)
                cls.check_schema(s)
                v = validators[schema.id] = cls(s)
            try:
                doc = json.loads(message.data)
            except ValueError as e:
                print(f"{channel.topic} message {message.sequence}: not JSON: {e}")
                return 1
            errors = sorted(v.iter_errors(doc), key=lambda e: list(e.path))
            if errors:
                e = errors[0]
                where = "/".join(str(p) for p in e.path)
                print(f"{channel.topic} message {message.sequence}: field {where!r}: {e.message}")
                return 1
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            total += 1
    print(json.dumps({"topics": counts, "messages": total}))
    return 0


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit(__doc__)
    sys.exit(main(sys.argv[1]))
