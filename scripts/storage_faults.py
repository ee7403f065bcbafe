"""Torn and corrupted session logs, at scale: a session's frame log (real JPEG frames) cut at every byte offset of
its last record, and one bit flipped at every byte of the log (one bit per byte); each damaged copy opened as the
server opens it. Records what was detected and what was lost.

    python scripts/storage_faults.py [--frames 4] [--out benchmarks/results/storage_faults.json]

A cut inside the last record must lose nothing acknowledged (the answer goes out after the record's fsync, so a
torn record was never acknowledged); a flipped bit must always be detected (CRC-32 catches every single-bit error),
the log cut at the damaged record, and the report must name exactly the answers from that record on as lost
(``answers_lost``): the damage destroyed them, the store says so instead of serving them.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from datetime import datetime, timezone
from pathlib import Path

from script_support import synthetic_jpegs

ROOT = Path(__file__).resolve().parents[1]
for p in (ROOT, ROOT / "server", ROOT / "client"):
    sys.path.insert(0, str(p))


def build(d: Path, frames: int) -> tuple[bytes, bytes, int]:
    """A store with ``frames`` records of real JPEG frames; (index before the last record, full log, start of the
    last record)."""
    from omgs_server.store import SessionStore

    imgs = [jpg for _, jpg in synthetic_jpegs(frames, 80, 60)[0]]
    s = SessionStore(d, fsync=False, create=True)
    s.set_meta(owner="o")
    for i, img in enumerate(imgs[:-1]):
        s.record(i, "pose", b"pose-%d" % i, frame_index=i, message=img)
    s.close()
    index = (d / "meta.sqlite").read_bytes()
    start = (d / "stream.log").stat().st_size
    s = SessionStore(d, fsync=False)
    s.record(frames - 1, "pose", b"pose-last", frame_index=frames - 1, message=imgs[-1])
    s.close()
    return index, (d / "stream.log").read_bytes(), start


def _open(d: Path, index: bytes | None, log: bytes):
    from omgs_server.store import SessionStore

    for p in list(d.glob("meta.sqlite*")) + list(d.glob("stream.log.damaged-*")):
        p.unlink()
    if index is not None:
        (d / "meta.sqlite").write_bytes(index)
    (d / "stream.log").write_bytes(log)
    s = SessionStore(d, fsync=False)
    try:
        return s.recovery, s.counts()["last_seq"], (d / "stream.log").stat().st_size
    finally:
        s.close()


def main(argv: list[str] | None = None) -> int:
    from omgs_server.store import scan_log

    import logging

    logging.getLogger("omgs").setLevel(logging.ERROR)  # each damaged copy logs its repair: thousands of lines
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=4)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "storage_faults.json"))
    args = ap.parse_args(argv)
    t0 = time.monotonic()
    with tempfile.TemporaryDirectory(prefix="omgs-storage-") as tmp:
        d = Path(tmp) / "s"
        index, log, start = build(d, args.frames)
        full_index = (d / "meta.sqlite").read_bytes()
        records, _, _ = scan_log(log)
        n = len(records)
        # torn: every cut inside the last record, with the index as it was before that record
        torn = {"cases": 0, "detected": 0, "acknowledged_lost": 0, "wrong": []}
        for k in range(1, len(log) - start):
            rec, last, size = _open(d, index, log[:start + k])
            torn["cases"] += 1
            ok = rec is not None and "torn" in rec["problems"][0] and last == n - 2 and size == start
            torn["detected"] += ok
            torn["acknowledged_lost"] += (rec or {}).get("answers_lost", 0)
            if not ok and len(torn["wrong"]) < 5:
                torn["wrong"].append({"cut": start + k, "recovery": rec, "last_seq": last})
        # flipped: one bit at every byte of the log, with the full index (every record acknowledged)
        flip = {"cases": 0, "detected": 0, "cut_at_damaged_record": 0, "report_exact": 0,
                "acknowledged_answers_reported_lost": 0, "wrong": []}
        starts = [0] + [r.end for r in records[:-1]]
        j = 0
        for byte in range(len(log)):
            while j + 1 < n and starts[j + 1] <= byte:
                j += 1
            damaged = bytearray(log)
            damaged[byte] ^= 1 << (byte % 8)
            rec, last, size = _open(d, full_index, bytes(damaged))
            flip["cases"] += 1
            detected = rec is not None and "problems" in rec
            flip["detected"] += detected
            flip["cut_at_damaged_record"] += size == starts[j]
            exact = detected and rec.get("answers_lost") == n - j and last == j - 1
            flip["report_exact"] += exact
            flip["acknowledged_answers_reported_lost"] += (rec or {}).get("answers_lost", 0)
            if not exact and len(flip["wrong"]) < 5:
                flip["wrong"].append({"byte": byte, "record": j, "recovery": rec, "last_seq": last})
        shutil.rmtree(d)
    out = {"kind": "storage_faults", "date": datetime.now(timezone.utc).isoformat(timespec="seconds"),
           "commit": subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True,
                                    check=False).stdout.strip(),
           "machine": {"hostname": socket.gethostname(), "platform": platform.platform(), "cpus": os.cpu_count()},
           "command": "python scripts/storage_faults.py --frames %d" % args.frames,
           "log_bytes": len(log), "records": n, "last_record_bytes": len(log) - start,
           "torn_last_record": torn, "bit_flips": flip, "seconds": round(time.monotonic() - t0, 1)}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=2) + "\n")
    print(json.dumps({k: out[k] for k in ("log_bytes", "records", "seconds")}))
    print(json.dumps({"torn": {k: v for k, v in torn.items() if k != "wrong"},
                      "flips": {k: v for k, v in flip.items() if k != "wrong"}}))
    ok = (torn["detected"] == torn["cases"] and torn["acknowledged_lost"] == 0
          and flip["detected"] == flip["cases"] == flip["report_exact"])
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
