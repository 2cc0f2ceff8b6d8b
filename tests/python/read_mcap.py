"""Reads an se3 recording with the third-party `mcap` reader and its protobuf
decoder, and prints what the Rust test checks as one JSON object:
channel counts and schemas, the metadata, and the decoded fields of the
truth, estimate and command messages (tick-ordered)."""

import json
import sys

from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory


def vec(v):
    return [v.x, v.y, v.z]


def main(path):
    out = {"channels": {}, "metadata": {}, "truth": [], "estimate": [], "command": [],
           "tracking": 0, "tf_children": [], "scene_entities": [], "log_times_ok": True}
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        for ch in summary.channels.values():
            schema = summary.schemas.get(ch.schema_id)
            out["channels"][ch.topic] = {
                "schema": schema.name if schema else None,
                "encoding": schema.encoding if schema else None,
                "message_encoding": ch.message_encoding,
                "count": summary.statistics.channel_message_counts.get(ch.id, 0),
            }
        for m in reader.iter_metadata():
            out["metadata"][m.name] = dict(m.metadata)
        children = set()
        entities = set()
        for schema, channel, message, decoded in reader.iter_decoded_messages(log_time_order=False):
            if message.log_time <= 0 or message.publish_time <= 0:
                out["log_times_ok"] = False
            t = channel.topic
            if t == "/se3/truth":
                out["truth"].append([decoded.header.tick] + vec(decoded.position_m)
                                    + [decoded.attitude.w, decoded.attitude.x,
                                       decoded.attitude.y, decoded.attitude.z])
            elif t == "/se3/estimate":
                out["estimate"].append([decoded.header.tick] + vec(decoded.position_m))
            elif t == "/se3/command":
                out["command"].append([decoded.header.tick, decoded.thrust_n]
                                      + vec(decoded.torque_nm))
            elif t == "/se3/tracking":
                out["tracking"] += 1
            elif t == "/tf":
                for tr in decoded.transforms:
                    children.add(tr.parent_frame_id + "->" + tr.child_frame_id)
            elif t == "/se3/viz/scene":
                for e in decoded.entities:
                    entities.add(e.id)
        out["tf_children"] = sorted(children)
        out["scene_entities"] = sorted(entities)
    for k in ("truth", "estimate", "command"):
        out[k].sort(key=lambda r: r[0])
    json.dump(out, sys.stdout)


if __name__ == "__main__":
    main(sys.argv[1])
