"""One misbehaving client for scripts/bench-hostile: runs CASE against the server for a while,
at a bounded rate, and tallies how each attempt was answered, so the script can check that every
hostile attempt got the answer the server documents while well-behaved clients were measured
beside it.

    python bench_hostile.py CASE --http HOST:PORT --grpc HOST:PORT --duration S --json OUT
      [--rate N] [--connections N] [--head-timeout-ms MS]

Cases (the expected answer in brackets; anything else is counted as unexpected):
  grpc-garbage     undecodable protobuf messages on PoseCompletion/Complete: invalid tag,
                   truncated length, overlong varint, nested groups, random bytes
                   [INVALID_ARGUMENT]
  grpc-oversized   a 5 MiB message, over the 4 MiB default body limit [OUT_OF_RANGE]
  http-bad-body    bodies that are not JSON, or JSON of the wrong shape, on one keep-alive
                   connection [400 or 422, connection kept]
  http-huge-header a 200 KB header on a fresh connection [431]
  slowloris        --connections connections, each sending its request head one byte every
                   100 ms, never finishing [closed by the server, no answer, within the head
                   timeout plus 1 s]
  conn-flood       --connections idle connections opened at once, then --rate new ones a second
                   whatever the count [each closed without an answer: at once past the
                   server's limit, at the head timeout below it]

Needs grpcio only for the grpc-* cases (the client's environment, .venv-client, has it).
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import json
import os
import random
import selectors
import socket
import sys
import threading
import time

COMPLETE = "/sdrgain.v1.PoseCompletion/Complete"
GOOD_POSE = {"keypoints": [[100.0 + 3 * i, 200.0 + 7 * i, 0.9] for i in range(17)]}


class Tally:
    """Outcomes by name, and whether each outcome was the expected one."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.expected: collections.Counter[str] = collections.Counter()
        self.unexpected: collections.Counter[str] = collections.Counter()
        self.lifetimes_ms: list[float] = []

    def add(self, outcome: str, ok: bool) -> None:
        with self.lock:
            (self.expected if ok else self.unexpected)[outcome] += 1


def paced(duration: float, rate: float):
    """Yields at most `rate` times a second until `duration` has passed."""
    start = time.monotonic()
    n = 0
    while True:
        now = time.monotonic()
        if now - start >= duration:
            return
        due = start + n / rate
        if due > now:
            time.sleep(due - now)
        n += 1
        yield n


def garbage_messages() -> list[bytes]:
    """Bytes that are not a protobuf message (each fails to decode, whatever the schema)."""
    return [
        b"\x00" + os.urandom(32),  # field number 0: an invalid tag
        b"\x0a\x64" + b"x" * 5,  # a length past the end
        b"\x08" + b"\x80" * 10 + b"\x01",  # a varint longer than 10 bytes
        b"\x0b" * 200,  # groups nested 200 deep, never ended
        b"\x0f\x01\x02",  # wire type 7 does not exist
        b"\x0d\x01",  # a fixed32 cut short
    ]


def grpc_case(args, tally: Tally, payloads: list[bytes], expect: str) -> None:
    import grpc

    with grpc.insecure_channel(args.grpc, options=[("grpc.max_send_message_length", 64 << 20)]) as ch:
        call = ch.unary_unary(COMPLETE)  # no serializer: the bytes go as they are
        for n in paced(args.duration, args.rate):
            try:
                call(payloads[n % len(payloads)], timeout=5)
                tally.add("OK", False)
            except grpc.RpcError as e:
                code = e.code().name
                tally.add(code, code == expect)


def http_bad_body(args, tally: Tally) -> None:
    import http.client

    host, port = args.http.rsplit(":", 1)
    bodies = [
        b"{",
        b"not json",
        b'{"layout": "coco17", "poses": "x"}',
        b"[]",
        json.dumps({"layout": "coco17", "poses": [{"keypoints": [[1, 2]]}]}).encode(),
    ]
    conn = http.client.HTTPConnection(host, int(port), timeout=5)
    for n in paced(args.duration, args.rate):
        try:
            conn.request("POST", "/v1/complete", bodies[n % len(bodies)], {"content-type": "application/json"})
            r = conn.getresponse()
            r.read()
            tally.add(str(r.status), r.status in (400, 422) and not r.will_close)
        except (OSError, http.client.HTTPException) as e:
            tally.add(type(e).__name__, False)
            conn.close()
            conn = http.client.HTTPConnection(host, int(port), timeout=5)
    conn.close()


def read_all(sock: socket.socket, limit: float) -> bytes:
    """What the server sends until it closes (or `limit` seconds pass)."""
    sock.settimeout(limit)
    out = b""
    try:
        while chunk := sock.recv(65536):
            out += chunk
    except (TimeoutError, ConnectionResetError):
        pass
    return out


def http_huge_header(args, tally: Tally) -> None:
    host, port = args.http.rsplit(":", 1)
    body = json.dumps({"layout": "coco17", "poses": [GOOD_POSE]}).encode()
    head = (
        f"POST /v1/complete HTTP/1.1\r\nhost: x\r\ncontent-type: application/json\r\n"
        f"x-filler: {'a' * 200_000}\r\ncontent-length: {len(body)}\r\n\r\n"
    ).encode()
    for _ in paced(args.duration, args.rate):
        try:
            with socket.create_connection((host, int(port)), timeout=5, source_address=(args.source, 0)) as s:
                with contextlib.suppress(OSError):  # it may answer and close before reading it all
                    s.sendall(head + body)
                answer = read_all(s, 5)
            status = answer.split(b" ", 2)[1].decode() if answer.startswith(b"HTTP/1.1 ") else "no answer"
            tally.add(status, status == "431")
        except OSError as e:
            tally.add(type(e).__name__, False)


def trickle(args, tally: Tally, byte_every: float | None, flood: bool) -> None:
    """Holds --connections connections; each sends one byte of an endless request head every
    `byte_every` seconds (None: nothing). A connection the server closes is tallied (expected
    when no answer came, within the head timeout plus 1 s) and replaced; with `flood`, new
    connections are opened whatever the count. After the first --connections, at most --rate
    connections are opened a second."""
    host, port = args.http.rsplit(":", 1)
    sel = selectors.DefaultSelector()
    head = b"POST /v1/complete HTTP/1.1\r\nhost: x\r\n" + b"x-slow: " + b"a" * 100_000
    limit_ms = args.head_timeout_ms + 1000
    state: dict[socket.socket, list] = {}  # socket -> [opened at, bytes sent, answer]

    def open_one() -> None:
        try:
            s = socket.create_connection((host, int(port)), timeout=2, source_address=(args.source, 0))
        except OSError as e:
            tally.add(f"connect {type(e).__name__}", False)
            return
        s.setblocking(False)
        sel.register(s, selectors.EVENT_READ)
        state[s] = [time.monotonic(), 0, b""]

    def closed(s: socket.socket) -> None:
        opened, _, answer = state.pop(s)
        sel.unregister(s)
        s.close()
        ms = (time.monotonic() - opened) * 1000
        tally.lifetimes_ms.append(ms)
        if answer:
            tally.add("answered " + answer.split(b"\r\n", 1)[0].decode(errors="replace"), False)
        else:
            tally.add("closed, no answer" if ms <= limit_ms else "closed late", ms <= limit_ms)

    for _ in range(args.connections):  # the initial fill, at once
        open_one()
    end = time.monotonic() + args.duration
    next_byte = next_open = time.monotonic()
    while time.monotonic() < end:
        now = time.monotonic()
        if now >= next_open and (flood or len(state) < args.connections):
            open_one()
            next_open = now + 1 / args.rate
        if byte_every is not None and now >= next_byte:
            for s, st in list(state.items()):
                try:
                    s.send(head[st[1] : st[1] + 1])
                    st[1] += 1
                except BlockingIOError:
                    pass
                except OSError:
                    closed(s)
            next_byte = now + byte_every
        for key, _ in sel.select(timeout=0.01):
            s = key.fileobj
            try:
                data = s.recv(65536)
            except (BlockingIOError, InterruptedError):
                continue
            except OSError:
                data = b""
            if data:
                state[s][2] += data
            else:
                closed(s)
    for s in list(state):  # still open at the end: not a failure of the server
        sel.unregister(s)
        s.close()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument(
        "case",
        choices=["grpc-garbage", "grpc-oversized", "http-bad-body", "http-huge-header", "slowloris", "conn-flood"],
    )
    ap.add_argument("--http", default="127.0.0.1:8080")
    ap.add_argument("--grpc", default="127.0.0.1:50051")
    ap.add_argument("--duration", type=float, default=5.0)
    ap.add_argument("--rate", type=float, default=200.0, help="attempts a second (the bounded cases)")
    ap.add_argument("--connections", type=int, default=200, help="connections held (slowloris, conn-flood)")
    ap.add_argument("--head-timeout-ms", type=int, default=5000, help="the server's --header-read-timeout-ms")
    ap.add_argument(
        "--source",
        default="127.0.0.2",
        help="local address of the raw-socket cases' connections (on loopback any 127.x is this "
        "host: a peer apart from well-behaved clients on 127.0.0.1)",
    )
    ap.add_argument("--json", help="write the tally here")
    args = ap.parse_args(argv)
    random.seed(0)
    tally = Tally()
    t0 = time.monotonic()
    if args.case == "grpc-garbage":
        grpc_case(args, tally, garbage_messages(), "INVALID_ARGUMENT")
    elif args.case == "grpc-oversized":
        grpc_case(args, tally, [b"\x0a" + b"\xff\xff\xff\x02" + b"x" * (5 << 20)], "OUT_OF_RANGE")
    elif args.case == "http-bad-body":
        http_bad_body(args, tally)
    elif args.case == "http-huge-header":
        http_huge_header(args, tally)
    elif args.case == "slowloris":
        trickle(args, tally, byte_every=0.1, flood=False)
    else:
        trickle(args, tally, byte_every=None, flood=True)
    seconds = time.monotonic() - t0
    life = sorted(tally.lifetimes_ms)
    report = {
        "case": args.case,
        "seconds": round(seconds, 2),
        "attempts": sum(tally.expected.values()) + sum(tally.unexpected.values()),
        "expected": dict(tally.expected),
        "unexpected": dict(tally.unexpected),
        "closed_after_ms_p50": round(life[len(life) // 2], 1) if life else None,
        "closed_after_ms_max": round(life[-1], 1) if life else None,
        "closed_within_100ms": sum(1 for t in life if t < 100),
        # this client's own CPU (user + system): on a shared machine, taken from the server's
        "cpu_s": round(sum(os.times()[:2]), 2),
    }
    if args.json:
        with open(args.json, "w") as f:
            json.dump(report, f, indent=1)
    bad = sum(tally.unexpected.values())
    print(
        f"{args.case}: {report['attempts']} attempts in {seconds:.1f} s, "
        f"{report['attempts'] - bad} answered as documented, {bad} not {dict(tally.unexpected) or ''}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
