"""A Foxglove WebSocket protocol client (ws-protocol v1) for the tests.

Connects to URL (retrying until TIMEOUT seconds have passed), offering the
subprotocol under both its names (SUBPROTOCOLS), reads the
server's channel advertisements, subscribes to TOPICS, and collects COUNT
messages of each, decoded with the schema each channel was advertised with.
Prints, as JSON: the server's name and the subprotocol it chose, and per topic, the advertised schema name and encodings, the
number of messages and their decoded summaries.

Usage: python ws_client.py URL COUNT TIMEOUT TOPIC [TOPIC ...]
"""
import asyncio
import base64
import json
import struct
import sys
import time

import websockets

from foxglove_schemas import decoder, summary

# The Foxglove SDK's server speaks the ws-protocol v1 message set under the
# name foxglove.sdk.v1 (earlier servers: foxglove.websocket.v1); the client
# offers both and reports which the server chose.
SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]
MESSAGE_DATA = 0x01


async def connect(url, deadline):
    while True:
        try:
            return await websockets.connect(url, subprotocols=SUBPROTOCOLS, max_size=None)
        except OSError:
            if time.monotonic() > deadline:
                raise
            await asyncio.sleep(0.2)


async def main(url, count, timeout, topics):
    deadline = time.monotonic() + timeout
    ws = await connect(url, deadline)
    assert ws.subprotocol in SUBPROTOCOLS, ws.subprotocol
    channels = {}  # topic -> advertised channel
    subs = {}  # subscription id -> topic
    decoders = {}
    got = {t: [] for t in topics}
    server_info = None
    while time.monotonic() < deadline and any(len(got[t]) < count for t in topics):
        try:
            raw = await asyncio.wait_for(ws.recv(), max(0.1, deadline - time.monotonic()))
        except asyncio.TimeoutError:
            break
        if isinstance(raw, str):
            msg = json.loads(raw)
            if msg["op"] == "serverInfo":
                server_info = msg
            elif msg["op"] == "advertise":
                new = []
                for c in msg["channels"]:
                    if c["topic"] in topics and c["topic"] not in channels:
                        channels[c["topic"]] = c
                        sub = len(subs) + 1
                        subs[sub] = c["topic"]
                        schema = c["schema"]
                        data = base64.b64decode(schema) if c.get("schemaEncoding") == "protobuf" else schema.encode()
                        decoders[sub] = decoder(c["schemaName"], c.get("schemaEncoding"), data, c["encoding"])
                        new.append({"id": sub, "channelId": c["id"]})
                if new:
                    await ws.send(json.dumps({"op": "subscribe", "subscriptions": new}))
        elif raw[0] == MESSAGE_DATA:
            sub, _log_time = struct.unpack_from("<IQ", raw, 1)
            topic = subs[sub]
            if len(got[topic]) < count:
                got[topic].append(summary(topic, decoders[sub](raw[13:])))
    await ws.close()
    out = {
        "server": server_info and server_info.get("name"),
        "subprotocol": ws.subprotocol,
        "topics": {
            t: {
                "schema_name": channels.get(t, {}).get("schemaName"),
                "schema_encoding": channels.get(t, {}).get("schemaEncoding"),
                "message_encoding": channels.get(t, {}).get("encoding"),
                "count": len(got[t]),
                "messages": got[t],
            }
            for t in topics
        },
    }
    json.dump(out, sys.stdout)


if __name__ == "__main__":
    url, count, timeout, *topics = sys.argv[1:]
    asyncio.run(main(url, int(count), float(timeout), topics))
