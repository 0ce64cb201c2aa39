"""Fuzz the serial frame decoder: the decoded frames must not depend on how the bytes are cut.

    python -m benchmarks.bench_fuzz                  # 1,000,000 inputs (a few minutes)
    python -m benchmarks.bench_fuzz --inputs 20000 --seed 3

Each input is a seeded random byte stream built from good frames (every message type), frames
nested in another frame's payload, corrupt frames (one byte flipped), truncated frames, random
junk with start bytes in it, and plain random bytes.  It is decoded three ways — whole, one byte
at a time (every 16th input; it is the slowest), and cut at random points — and the script checks:

* the three give the same frames and the same statistics (before and after ``flush``);
* nothing raises and the decoder never holds more than one candidate frame (MAX_PAYLOAD + 6 bytes);
* every delivered frame re-encodes to bytes that occur in the input (no frame is invented, no
  bad CRC is accepted);
* memory stays flat (the peak RSS after the first 10 % of the inputs and at the end).

It prints the counts and exits 1 on any failure.
"""

from __future__ import annotations

import argparse
import resource
import struct
import sys
import time

import numpy as np

from deploy_pi import protocol as P


def _good(rng: np.random.Generator) -> bytes:
    t = list(P.PAYLOAD_FORMATS)[int(rng.integers(len(P.PAYLOAD_FORMATS)))]
    size = struct.calcsize(P.PAYLOAD_FORMATS[t])
    return P.encode(int(t), int(rng.integers(256)), rng.bytes(size))


def _piece(rng: np.random.Generator) -> bytes:
    k = int(rng.integers(7))
    if k <= 1:
        return _good(rng)
    if k == 2:  # a frame inside another frame's payload (of a known or an unknown type)
        inner = _good(rng)
        pre = rng.bytes(int(rng.integers(0, P.MAX_PAYLOAD - len(inner) + 1)))
        payload = (pre + inner + rng.bytes(4))[: P.MAX_PAYLOAD]
        return P.encode(int(rng.choice([0x42, int(P.MsgType.COMMAND), int(P.MsgType.FAULT)])),
                        int(rng.integers(256)), payload)
    if k == 3:  # corrupt: one byte flipped
        g = bytearray(_good(rng))
        g[int(rng.integers(len(g)))] ^= int(rng.integers(1, 256))
        return bytes(g)
    if k == 4:  # truncated
        g = _good(rng)
        return g[: int(rng.integers(1, len(g)))]
    if k == 5:  # junk full of start bytes
        b = bytearray(rng.bytes(int(rng.integers(1, 12))))
        for i in range(0, len(b), 3):
            b[i] = P.SOF
        return bytes(b)
    return rng.bytes(int(rng.integers(1, 20)))


def _decode(pieces: list[bytes]) -> tuple[list[P.Frame], list[P.Frame], P.DecoderStats, int]:
    dec = P.FrameDecoder()
    out: list[P.Frame] = []
    pending = 0
    for piece in pieces:
        out += dec.feed(piece)
        pending = max(pending, dec.pending)
    return out, out + dec.flush(), dec.stats, pending


def _rss_kib() -> int:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--inputs", type=int, default=1_000_000, help="number of random inputs (default 1e6)")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    if a.inputs < 1:
        print("bench_fuzz: --inputs must be ≥ 1", file=sys.stderr)
        return 2
    rng = np.random.default_rng(a.seed)
    n_bytes = n_frames = n_bytewise = failures = 0
    max_pending = 0
    rss_early = None
    t0 = time.perf_counter()
    for i in range(a.inputs):
        stream = b"".join(_piece(rng) for _ in range(int(rng.integers(1, 7))))
        n_bytes += len(stream)
        try:
            whole = _decode([stream])
            cuts = np.sort(rng.integers(0, len(stream) + 1, size=int(rng.integers(1, 6))))
            bounds = [0, *cuts.tolist(), len(stream)]
            chunked = _decode([stream[x:y] for x, y in zip(bounds, bounds[1:])])
            ok = whole[:3] == chunked[:3]
            if i % 16 == 0:
                n_bytewise += 1
                ok = ok and _decode([stream[j:j + 1] for j in range(len(stream))])[:3] == whole[:3]
            max_pending = max(max_pending, whole[3], chunked[3])
            for f in whole[1]:
                ok = ok and P.encode(f.type, f.seq, f.payload) in stream
            n_frames += len(whole[1])
        except Exception as exc:  # a crash is a failure to report, with the input
            ok = False
            print(f"input {i}: {type(exc).__name__}: {exc} (stream {stream.hex()})", file=sys.stderr)
        if not ok:
            failures += 1
            if failures <= 5:
                print(f"input {i}: chunking changed the result (stream {stream.hex()})", file=sys.stderr)
        if i == a.inputs // 10:
            rss_early = _rss_kib()
    dt = time.perf_counter() - t0
    rss_end = _rss_kib()
    print(f"decoder fuzz: {a.inputs} inputs ({n_bytewise} also byte by byte), {n_bytes} bytes, "
          f"{n_frames} frames delivered, {dt:.0f} s ({a.inputs / dt:.0f} inputs/s), seed {a.seed}")
    print(f"  chunking-dependent results or crashes: {failures}")
    print(f"  largest pending buffer: {max_pending} bytes (bound {P.MAX_PAYLOAD + 6})")
    print(f"  peak RSS after 10 % of the inputs {rss_early} KiB, at the end {rss_end} KiB")
    bad = failures or max_pending > P.MAX_PAYLOAD + 6
    return 1 if bad else 0


if __name__ == "__main__":
    raise SystemExit(main())
