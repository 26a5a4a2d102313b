"""Reads a `wavecrab log export --foxglove` file with the `mcap` package and checks its 3D
scene against the schema Foxglove publishes (the `foxglove-schemas-protobuf` package):
the `/scene` channel is `foxglove.SceneUpdate` in protobuf, its schema is a descriptor set that
defines it, and every message decodes both with that descriptor (mcap-protobuf-support) and
with Foxglove's own compiled message.

Usage: python3 check_foxglove.py FILE
Prints a JSON object {"scenes": n, "legs": n, "transforms": n} and exits 0, or says what is
wrong and exits 1.
"""

import json
import sys

try:
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
    from google.protobuf import descriptor_pb2
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory
except ImportError as e:  # pragma: no cover - a setup problem, said plainly
    sys.exit(f"{e}: install the test requirements: python3 -m pip install -r tests/python/requirements.txt")


def main(path: str) -> int:
    scenes = transforms = 0
    legs = None
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for schema, channel, message, decoded in reader.iter_decoded_messages(topics=["/scene", "/tf"]):
            if channel.topic == "/tf":
                if schema.name != "foxglove.FrameTransforms":
                    print(f"/tf: schema {schema.name!r}")
                    return 1
                transforms += 1
                continue
            if (schema.name, schema.encoding, channel.message_encoding) != (
                "foxglove.SceneUpdate",
                "protobuf",
                "protobuf",
            ):
                print(f"/scene: schema {schema.name!r} ({schema.encoding}), messages {channel.message_encoding}")
                return 1
            fds = descriptor_pb2.FileDescriptorSet.FromString(schema.data)
            names = {f"{fd.package}.{m.name}" for fd in fds.file for m in fd.message_type}
            if "foxglove.SceneUpdate" not in names:
                print(f"/scene: the schema's descriptor set does not define foxglove.SceneUpdate: {sorted(names)}")
                return 1
            official = SceneUpdate.FromString(message.data)
            if official.SerializeToString() != decoded.SerializeToString():
                print(f"/scene message {scenes}: Foxglove's SceneUpdate reads it differently")
                return 1
            feet = [e for e in official.entities if e.id == "feet_commanded"]
            if len(feet) != 1 or not feet[0].spheres:
                print(f"/scene message {scenes}: no commanded feet")
                return 1
            legs = len(feet[0].spheres)
            scenes += 1
    if scenes == 0:
        print("no /scene message")
        return 1
    print(json.dumps({"scenes": scenes, "legs": legs, "transforms": transforms}))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1]))
