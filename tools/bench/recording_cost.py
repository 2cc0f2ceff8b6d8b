#!/usr/bin/env python3
"""What recording costs the stack: realtime runs with and without `--record`, alternated in one sitting.

    python3 tools/bench/recording_cost.py [--pairs 3] [--duration 20] [--se3 target/release/se3]

Each pair runs `se3 run --duration D --json` once plain and once with `--record FILE.mcap` (the order alternates
from pair to pair). Per run: the end-to-end loop latency p50/p99 (truth k -> command k) from the summary, the CPU
of the launcher and the four processes together (rusage of the waited-for children) over the wall time, and with
a recording its size per simulated second. Standard library only.
"""

import argparse
import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import tempfile
import time


def cpu_model():
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def one_run(se3, duration, instance, record):
    cmd = [se3, "run", "--duration", str(duration), "--json", "--instance", instance]
    if record:
        cmd += ["--record", record]
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.monotonic()
    out = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.monotonic() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if out.returncode != 0:
        sys.exit(f"{' '.join(cmd)} exited {out.returncode}:\n{out.stderr[-2000:]}")
    summary = json.loads(out.stdout)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    row = {
        "record": bool(record),
        "p50_us": summary["loop_latency_p50_us"],
        "p99_us": summary["loop_latency_p99_us"],
        "cpu_percent": 100.0 * cpu / wall,
        "wall_s": wall,
    }
    if record:
        row["bytes_per_sim_s"] = os.path.getsize(record) / duration
        rec = summary.get("recording") or {}
        row["dropped"] = rec.get("dropped", None)
    return row


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pairs", type=int, default=3)
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--se3", default="target/release/se3")
    a = ap.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(a.pairs):
            order = [False, True] if i % 2 == 0 else [True, False]
            for rec in order:
                path = os.path.join(tmp, f"run{i}.mcap") if rec else None
                row = one_run(a.se3, a.duration, f"reccost{os.getpid()}", path)
                rows.append(row)
                print(json.dumps(row), file=sys.stderr)
    print(f"CPU: {cpu_model()}, {os.cpu_count()} CPUs; load average before the last run "
          f"{os.getloadavg()[0]:.2f}; {a.pairs} pairs of {a.duration:g} s realtime runs")
    print(f"| run | p50 µs (median) | p99 µs (median) | p99 µs (runs) | CPU % of a core (median) | bytes / sim s |")
    print("|---|---|---|---|---|---|")
    for rec in (False, True):
        rs = [r for r in rows if r["record"] == rec]
        med = lambda k: statistics.median(r[k] for r in rs)
        size = f"{med('bytes_per_sim_s') / 1e3:.0f} kB" if rec else "–"
        print(f"| {'--record' if rec else 'plain'} | {med('p50_us'):.0f} | {med('p99_us'):.0f} | "
              f"{', '.join('%.0f' % r['p99_us'] for r in rs)} | {med('cpu_percent'):.1f} | {size} |")
    plain = [r for r in rows if not r["record"]]
    rec = [r for r in rows if r["record"]]
    p99 = statistics.median(r["p99_us"] for r in rec) / statistics.median(r["p99_us"] for r in plain)
    cpu = statistics.median(r["cpu_percent"] for r in rec) - statistics.median(r["cpu_percent"] for r in plain)
    print(f"\nrecording: p99 x{p99:.3f} ({100 * (p99 - 1):+.1f} %), CPU {cpu:+.2f} % of a core")


if __name__ == "__main__":
    main()
