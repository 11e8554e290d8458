"""Decoding of Foxglove messages from the schemas a file or server publishes.

A protobuf channel's schema is a FileDescriptorSet (foxglove's well-known
schemas, e.g. foxglove.PoseInFrame); a JSON channel's is a JSON Schema.
"""
import json

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory


class ProtobufDecoder:
    """Decodes the messages of one protobuf schema."""

    def __init__(self, name, data):
        files = descriptor_pb2.FileDescriptorSet.FromString(bytes(data)).file
        pool = descriptor_pool.DescriptorPool()
        added = set()
        pending = list(files)
        # A file can be added once every file it imports is in the pool.
        while pending:
            ready = [f for f in pending if all(d in added for d in f.dependency)]
            if not ready:
                raise ValueError(f"schema {name}: unresolvable imports")
            for f in ready:
                pool.Add(f)
                added.add(f.name)
                pending.remove(f)
        self.cls = message_factory.GetMessageClass(pool.FindMessageTypeByName(name))

    def decode(self, payload):
        msg = self.cls()
        msg.ParseFromString(bytes(payload))
        return msg


def decoder(schema_name, schema_encoding, data, message_encoding):
    """A function decoding one message of the channel, or an error naming what is unknown."""
    if message_encoding == "protobuf" and schema_encoding == "protobuf":
        return ProtobufDecoder(schema_name, data).decode
    if message_encoding == "json" and schema_encoding == "jsonschema":
        json.loads(bytes(data))  # the schema itself must be JSON
        return lambda payload: json.loads(bytes(payload))
    raise ValueError(f"unknown encodings {message_encoding}/{schema_encoding} of {schema_name}")


def exact(v):
    """A double as the shortest text that reads back to it (repr): the tests
    compare estimates bit for bit, and a JSON reader may round numbers."""
    return repr(float(v))


def summary(topic, msg):
    """The figures the tests check, of one decoded message."""
    if topic.endswith("/pose"):
        p = msg.pose.position
        return {"x": exact(p.x), "y": exact(p.y), "z": exact(p.z), "frame_id": msg.frame_id}
    if topic.endswith("/location"):
        meta = {kv.key: kv.value for kv in msg.metadata}
        return {
            "lat": msg.latitude,
            "lon": msg.longitude,
            "alt": msg.altitude,
            "covariance": [exact(c) for c in msg.position_covariance],
            "covariance_type": msg.position_covariance_type,
            "tick": int(meta["tick"]) if "tick" in meta else None,
        }
    if topic == "/camera/image":
        return {
            "width": msg.width,
            "height": msg.height,
            "encoding": msg.encoding,
            "bytes": len(msg.data),
        }
    if topic == "/camera/inliers":
        return {"inliers": len(msg.points[0].points) if msg.points else 0}
    return msg
