#!/usr/bin/env python3
"""A MAVLink peer for the tests: pymavlink listening on a loopback UDP port.

Usage: mavlink_peer.py WORLD_JSON RECORDING OUT_JSON

Binds 127.0.0.1 on a free port and prints it on the first line of stdout.
Every datagram is appended to RECORDING (the raw stream, for the Rust
parser) and parsed with pymavlink's ardupilotmega dialect, which checks each
frame's CRC. When stdin closes it writes OUT_JSON:

  {"bad": [reasons of frames that failed to parse or check],
   "messages": [{"type", "seq", "sys", "comp", "t" (monotonic s), fields...,
                 and for GPS_INPUT "x", "y": the position back in the world's
                 local metres through pyproj}]}
"""

import json
import os
import select
import socket
import sys
import time

from pymavlink.dialects.v20 import ardupilotmega as mavlink2
from pyproj import Transformer


def main():
    world_json, recording, out_json = sys.argv[1:4]
    with open(world_json) as f:
        world = json.load(f)
    to_world = Transformer.from_crs("EPSG:4326", world["crs"], always_xy=True)
    origin = world["local_origin"]

    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    print(sock.getsockname()[1], flush=True)

    mav = mavlink2.MAVLink(None)
    mav.robust_parsing = True
    messages, bad = [], []
    with open(recording, "wb") as rec:
        while True:
            # Sleeps until a datagram or the end of stdin: no polling.
            ready, _, _ = select.select([sock, sys.stdin], [], [])
            if sys.stdin in ready and not os.read(sys.stdin.fileno(), 4096):
                break
            if sock not in ready:
                continue
            data = sock.recv(65536)
            now = time.monotonic()
            rec.write(data)
            for m in mav.parse_buffer(data) or []:
                if m.get_type() == "BAD_DATA":
                    bad.append(str(getattr(m, "reason", "bad data")))
                    continue
                d = m.to_dict()
                d["type"] = m.get_type()
                d["seq"] = m.get_seq()
                d["sys"] = m.get_srcSystem()
                d["comp"] = m.get_srcComponent()
                d["t"] = now
                if d["type"] == "GPS_INPUT":
                    e, n = to_world.transform(m.lon * 1e-7, m.lat * 1e-7)
                    d["x"] = e - origin[0]
                    d["y"] = n - origin[1]
                messages.append(d)
    # NaN is not JSON: the floats pymavlink decodes as NaN go out as null.
    def clean(v):
        if isinstance(v, float) and v != v:
            return None
        if isinstance(v, list):
            return [clean(x) for x in v]
        return v

    with open(out_json, "w") as f:
        json.dump({"bad": bad, "messages": [{k: clean(v) for k, v in m.items()} for m in messages]}, f)


if __name__ == "__main__":
    main()
