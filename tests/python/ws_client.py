"""A Foxglove WebSocket client (subprotocol foxglove.sdk.v1, the `websockets`
package): connects, subscribes to every advertised channel, and prints as
JSON the advertised topics and how many binary message-data frames arrived
per topic within the given seconds."""

import asyncio
import json
import struct
import sys
import time

import websockets


async def main(url, seconds):
    out = {"subprotocol": None, "advertised": {}, "received": {}, "server": None}
    async with websockets.connect(url, subprotocols=["foxglove.sdk.v1"], max_size=None) as ws:
        out["subprotocol"] = ws.subprotocol
        by_sub = {}
        next_sub = 1
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            try:
                msg = await asyncio.wait_for(ws.recv(), timeout=max(0.01, deadline - time.monotonic()))
            except asyncio.TimeoutError:
                break
            if isinstance(msg, str):
                m = json.loads(msg)
                if m.get("op") == "serverInfo":
                    out["server"] = m.get("name")
                elif m.get("op") == "advertise":
                    subs = []
                    for ch in m["channels"]:
                        out["advertised"][ch["topic"]] = ch.get("schemaName")
                        by_sub[next_sub] = ch["topic"]
                        subs.append({"id": next_sub, "channelId": ch["id"]})
                        next_sub += 1
                    await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
            else:
                # opcode 1: message data, then u32 subscription id, u64 log time, payload.
                if msg[0] == 1:
                    (sub,) = struct.unpack_from("<I", msg, 1)
                    topic = by_sub.get(sub, str(sub))
                    out["received"][topic] = out["received"].get(topic, 0) + 1
    json.dump(out, sys.stdout)


if __name__ == "__main__":
    asyncio.run(main(sys.argv[1], float(sys.argv[2])))
