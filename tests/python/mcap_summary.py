"""Reads MCAP files with the `mcap` package and prints, as JSON, per file:
every channel with its schema and encodings, its message count, whether its
log times are monotonic in the order the file holds them, and every message decoded with the file's own
schema (summarised by foxglove_schemas.summary). A file that ends early (a
killed recorder's) is read record by record up to where it stops.

Usage: python mcap_summary.py FILE.mcap [FILE.mcap ...]
"""
import json
import sys

from mcap.reader import NonSeekingReader

from foxglove_schemas import decoder, summary


def read(path):
    channels = {}
    decoders = {}
    truncated = None
    with open(path, "rb") as f:
        reader = NonSeekingReader(f, validate_crcs=True)
        try:
            # In file order: a stream cut short by a kill yields all it holds
            # (log-time order would buffer to the end and yield nothing).
            for schema, channel, message in reader.iter_messages(log_time_order=False):
                c = channels.setdefault(
                    channel.topic,
                    {
                        "schema_name": schema.name if schema else None,
                        "schema_encoding": schema.encoding if schema else None,
                        "message_encoding": channel.message_encoding,
                        "count": 0,
                        "monotonic": True,
                        "last_log_time": None,
                        "messages": [],
                    },
                )
                if channel.id not in decoders:
                    decoders[channel.id] = decoder(
                        schema.name, schema.encoding, schema.data, channel.message_encoding
                    )
                msg = decoders[channel.id](message.data)
                c["count"] += 1
                if c["last_log_time"] is not None and message.log_time < c["last_log_time"]:
                    c["monotonic"] = False
                c["last_log_time"] = message.log_time
                c["messages"].append(summary(channel.topic, msg))
        except Exception as e:  # a file cut short by a kill
            truncated = f"{type(e).__name__}: {e}"
    return {"channels": channels, "truncated": truncated}


if __name__ == "__main__":
    json.dump({p: read(p) for p in sys.argv[1:]}, sys.stdout)
