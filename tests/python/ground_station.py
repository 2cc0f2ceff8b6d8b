"""A Zenoh ground station for the bridge tests: the third-party peer (the
`eclipse-zenoh` Python package) that reads a bridged stack's telemetry and sends
it operator requests. Prints one JSON object on stdout.

Modes:
  wrong-password  try to log in; report whether the session opened
  observer        decode estimates (the protobuf schema from the bridge), try a request
  operator        hold the operator link, check the rate limit, arm, take off, fly a
                  go-to, then end without closing anything (the link cut) with --cut
  watch           which instances publish estimates (and how they move) for --duration
  request         one request (hold); its reply (TLS: --ca, mutual TLS: --cert --key)
"""

import argparse
import json
import math
import os
import sys
import time

import zenoh
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory


def config(args, user=None, password=None):
    c = zenoh.Config()
    c.insert_json5("mode", '"client"')
    c.insert_json5("connect/endpoints", json.dumps([args.endpoint]))
    c.insert_json5("scouting/multicast/enabled", "false")
    if user is not None:
        c.insert_json5(
            "transport/auth/usrpwd", json.dumps({"user": user, "password": password})
        )
    if args.ca:
        tls = {"root_ca_certificate": args.ca}
        if args.cert:
            tls.update(
                {"connect_certificate": args.cert, "connect_private_key": args.key, "enable_mtls": True}
            )
        c.insert_json5("transport/link/tls", json.dumps(tls))
    return c


def decoder(session, instance, topic, within=15.0):
    """The message class of `topic`, built from the schema the bridge serves (asked
    again until `within` s: a bridge that is starting declares it a moment after it
    listens)."""
    end = time.monotonic() + within
    while time.monotonic() < end:
        for reply in session.get(f"se3/{instance}/schema/{topic}", timeout=5.0):
            if reply.ok is None:
                continue
            name = str(reply.ok.encoding).split(";", 1)[1]
            fds = descriptor_pb2.FileDescriptorSet.FromString(reply.ok.payload.to_bytes())
            pool = descriptor_pool.DescriptorPool()
            for f in fds.file:
                pool.Add(f)
            return message_factory.GetMessageClass(pool.FindMessageTypeByName(name))
        time.sleep(0.2)
    raise SystemExit(f"no schema for {topic}")


def request(session, instance, body, timeout=5.0):
    """The bridge's reply (a dict), or None when none came."""
    for reply in session.get(
        f"se3/{instance}/operator", payload=json.dumps(body), timeout=timeout
    ):
        if reply.ok is not None:
            return json.loads(reply.ok.payload.to_string())
    return None


class Telemetry:
    """The newest estimate and mission state, and the estimate's latency."""

    def __init__(self, session, instance):
        self.estimate_cls = decoder(session, instance, "estimate")
        self.mission_cls = decoder(session, instance, "mission")
        self.position = None
        self.state = None
        self.estimates = 0
        self.latencies_ms = []
        self.encoding = None
        self._subs = [
            session.declare_subscriber(f"se3/{instance}/estimate", self._estimate),
            session.declare_subscriber(f"se3/{instance}/mission", self._mission),
        ]

    def _estimate(self, sample):
        m = self.estimate_cls.FromString(sample.payload.to_bytes())
        self.latencies_ms.append((time.monotonic_ns() - m.header.publish_time_ns) * 1e-6)
        self.encoding = str(sample.encoding)
        self.position = [m.position_m.x, m.position_m.y, m.position_m.z]
        self.estimates += 1

    def _mission(self, sample):
        self.state = self.mission_cls.FromString(sample.payload.to_bytes()).state_name

    def wait(self, what, timeout):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if what():
                return True
            time.sleep(0.02)
        return False


def until_accepted(session, instance, body, timeout):
    """Sends `body` until the commander accepts it (an arm waits for a settled estimate)."""
    end = time.monotonic() + timeout
    last = None
    while time.monotonic() < end:
        last = request(session, instance, body)
        if last is not None and last["accepted"]:
            return last
        time.sleep(0.5)
    return last


def operator(args):
    s = zenoh.open(config(args, args.user, args.password))
    out = {}
    t = Telemetry(s, args.instance)
    token = s.liveliness().declare_token(f"se3/{args.instance}/link/{args.link}")
    out["telemetry"] = t.wait(lambda: t.position is not None and t.state is not None, 15)
    # The rate limit: a quick volley of harmless requests (disarm on the ground).
    started = time.monotonic()
    volley = [request(s, args.instance, {"request": "disarm"}) for _ in range(args.volley)]
    out["volley_s"] = time.monotonic() - started
    out["volley"] = [r["outcome"] if r else None for r in volley]
    if args.volley_only:
        print(json.dumps(out), flush=True)
        s.close()
        return
    time.sleep(args.volley_pause)
    out["arm"] = until_accepted(s, args.instance, {"request": "arm"}, 15)
    out["takeoff"] = request(s, args.instance, {"request": "takeoff", "height_m": args.height})
    out["holding"] = t.wait(lambda: t.state == "holding", 20)
    x, y, z = args.goto
    out["goto"] = request(s, args.instance, {"request": "goto", "x": x, "y": y, "z": z})
    near = lambda: t.position is not None and math.dist(t.position, [x, y, z]) < args.tolerance
    out["reached"] = t.wait(lambda: near() and t.state == "holding", 25)
    out["position"] = t.position
    out["state"] = t.state
    lat = sorted(t.latencies_ms)
    out["estimates"] = t.estimates
    out["latency_p50_ms"] = lat[len(lat) // 2] if lat else None
    out["latency_p99_ms"] = lat[int(len(lat) * 0.99)] if lat else None
    print(json.dumps(out), flush=True)
    if args.cut:
        # The link cut: the process ends without closing its session or its token.
        os._exit(0)
    del token
    s.close()


def observer(args):
    s = zenoh.open(config(args, args.user, args.password))
    t = Telemetry(s, args.instance)
    got = t.wait(lambda: t.estimates >= 20, 15)
    reply = request(s, args.instance, {"request": "arm"}, timeout=3.0)
    print(
        json.dumps(
            {
                "estimates": t.estimates if got else 0,
                "encoding": t.encoding,
                "position": t.position,
                "request_reply": reply,
            }
        )
    )
    s.close()


def wrong_password(args):
    try:
        s = zenoh.open(config(args, args.user, args.password))
    except Exception as e:  # the session is refused
        print(json.dumps({"opened": False, "error": str(e)}))
        return
    # A client that opened anyway must see nothing of the stack.
    got = []
    sub = s.declare_subscriber(f"se3/{args.instance}/estimate", lambda x: got.append(1))
    time.sleep(2.0)
    print(json.dumps({"opened": True, "estimates": len(got)}))
    del sub
    s.close()


def one_request(args):
    """One request (`hold`); the reply, or none (no session, or dropped by the rules)."""
    try:
        s = zenoh.open(config(args, args.user, args.password))
    except Exception as e:
        print(json.dumps({"opened": False, "error": str(e)}))
        return
    reply = request(s, args.instance, {"request": "hold"}, timeout=3.0)
    print(json.dumps({"opened": True, "reply": reply}))
    s.close()


def watch(args):
    s = zenoh.open(config(args))
    seen = {}
    classes = {}

    def on(sample):
        key = str(sample.key_expr)
        instance = key.split("/")[1]
        if instance not in classes:
            return
        m = classes[instance].FromString(sample.payload.to_bytes())
        v = m.velocity_body_m_s
        e = seen.setdefault(key, {"n": 0, "max_speed": 0.0, "positions": []})
        e["n"] += 1
        e["max_speed"] = max(e["max_speed"], math.sqrt(v.x**2 + v.y**2 + v.z**2))
        e["positions"].append([m.position_m.x, m.position_m.y, m.position_m.z])

    for instance in args.instances:
        classes[instance] = decoder(s, instance, "estimate")
    sub = s.declare_subscriber("se3/*/estimate", on)
    time.sleep(args.duration)
    del sub
    print(
        json.dumps(
            {
                k: {"n": e["n"], "max_speed": e["max_speed"], "last": e["positions"][-1]}
                for k, e in seen.items()
            }
        )
    )
    s.close()


def main():
    p = argparse.ArgumentParser()
    p.add_argument(
        "mode", choices=["wrong-password", "observer", "operator", "watch", "request"]
    )
    p.add_argument("--endpoint", required=True)
    p.add_argument("--instance", default="default")
    p.add_argument("--instances", nargs="*", default=[])
    p.add_argument("--user")
    p.add_argument("--password")
    p.add_argument("--link", default="gcs")
    p.add_argument("--height", type=float, default=1.0)
    p.add_argument("--goto", type=float, nargs=3, default=[1.0, 0.0, -1.0])
    p.add_argument("--tolerance", type=float, default=0.15)
    p.add_argument("--volley", type=int, default=0)
    p.add_argument("--volley-pause", type=float, default=0.0)
    p.add_argument("--duration", type=float, default=3.0)
    p.add_argument("--cut", action="store_true")
    p.add_argument("--volley-only", action="store_true")
    p.add_argument("--ca", help="TLS: the CA certificate (PEM)")
    p.add_argument("--cert", help="mutual TLS: this client's certificate (PEM)")
    p.add_argument("--key", help="mutual TLS: this client's private key (PEM)")
    args = p.parse_args()
    {
        "wrong-password": wrong_password,
        "observer": observer,
        "operator": operator,
        "watch": watch,
        "request": one_request,
    }[args.mode](args)


if __name__ == "__main__":
    sys.exit(main())
