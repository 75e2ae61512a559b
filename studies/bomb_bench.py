"""What hostile requests cost the other clients of ``kinrt-edge serve``: a well-behaved client's ping and inference
round trip with two bomb clients sending bombs all the while, against the same client on the idle server.

    python -m studies bomb_bench [--bundle DIR] [--protocol both] [--requests 50] [--threads 2] [--split-cores] [--json out.json]

The bombs: a 390 KB PNG that decodes to 20000 x 20000 pixels, a JPEG whose header says as much,
a 57 MiB list of numbers as ``state``, JSON nested 50,000 deep, 56 MiB of base64 as ``state``, shapes ``[0, 2**70]`` and of 70 dimensions (diyrobot-tcp);
the same list, a 50,000-deep msgpack, an array of 70 dimensions and one of 20000 x 20000 pixels declared (openpi). The
server runs in this process as ``serve`` runs it (its defaults: a 16 MiB message limit, so the 57 MiB bombs are
refused at their header, and 16 MiB/s per connection), the probe (ping, then one inference, ``--requests`` times) on a
thread, the two bomb clients in processes of their own, each sending its bombs one after another, all the while. Targets: ping under 100 ms, inference p99 within 2x idle.

``--split-cores`` gives the server (its event loop, decoding threads and ONNX Runtime's threads) one half of this
process's CPUs and the clients the other half, as on a network where a hostile client's CPU is not the server's: what
is left is what the bombs cost the server itself. Without it every process shares every core.
"""

from __future__ import annotations

import argparse
import base64
import json
import multiprocessing
import os
import socket
import struct
import time
import zlib
from pathlib import Path

import cv2
import numpy as np
from rich.console import Console
from rich.table import Table
from websockets.exceptions import ConnectionClosed
from websockets.frames import CloseCode
from websockets.sync.client import connect

from kinrt_edge.core.fsio import write_json
from kinrt_edge.runtime.bundle import resolve_bundle
from kinrt_edge.runtime.msgpack_numpy import packb, unpackb
from kinrt_edge.runtime.policy import Policy
from kinrt_edge.serving.diyrobot_wire import HEADER, encode_array, frame
from kinrt_edge.serving.read_budget import MIB
from kinrt_edge.serving.serve import ServeOptions, make_server
from kinrt_edge.serving.server_loop import BackgroundServer

PROTOCOLS = ("diyrobot-tcp", "openpi")
PING_TARGET_MS, P99_TARGET_RATIO = 100.0, 2.0
LIST_BOMB_BYTES = 57 << 20
DEEP = 50_000


def _chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


def png_bomb(width: int = 20000, height: int = 20000, block_rows: int = 500) -> bytes:
    """A real PNG of width x height black grey pixels (390 KB for 20000 x 20000; OpenCV decodes it to 1.2 GB of RGB)."""
    row = bytes(width + 1)  # filter byte 0, then the pixels
    deflate = zlib.compressobj(9, zlib.DEFLATED, -15)
    block = deflate.compress(row * block_rows) + deflate.flush(zlib.Z_FULL_FLUSH)  # byte-aligned, window reset: repeatable
    n = height * len(row)
    adler = ((n % 65521) << 16) | 1  # adler32 of n zero bytes
    stream = b"\x78\xda" + block * (height // block_rows) + deflate.flush() + struct.pack(">I", adler)
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", ihdr) + _chunk(b"IDAT", stream) + _chunk(b"IEND", b"")


def jpeg_bomb(width: int = 20000, height: int = 20000) -> bytes:
    """A real 16 x 16 JPEG whose frame header (SOF0) says width x height."""
    ok, data = cv2.imencode(".jpg", np.zeros((16, 16, 3), np.uint8))
    assert ok
    data = bytearray(data.tobytes())
    sof = data.index(b"\xff\xc0")
    data[sof + 5 : sof + 9] = struct.pack(">HH", height, width)
    return bytes(data)


def good_obs(policy: Policy) -> dict:
    """A request the policy serves: random frames (cam_* names, HWC) and the mean state."""
    rng = np.random.default_rng(0)
    size = policy.manifest.image_size
    slots = {"base_0_rgb": "cam_high", "left_wrist_0_rgb": "cam_left_wrist", "right_wrist_0_rgb": "cam_right_wrist"}
    images = {slots.get(n, n): rng.integers(0, 256, (size, size, 3), dtype=np.uint8) for n in policy.manifest.camera_names}
    return {"images": images, "state": policy.state_stats.mean.astype(np.float32), "prompt": "press the button", "seed": 0}


def tcp_bombs(obs: dict) -> dict[str, bytes]:
    """Framed diyrobot-tcp messages, each one bomb in an otherwise good request."""
    good = {"images": {k: encode_array(v) for k, v in obs["images"].items()}, "state": obs["state"].tolist(), "prompt": obs["prompt"]}
    camera = next(iter(good["images"]))
    predict = lambda **o: frame({"cmd": "predict", "obs": good | o})
    body = b'{"cmd": "predict", "obs": ' + b"[" * DEEP + b"]" * DEEP + b"}"
    return {
        "PNG 20000x20000": predict(images={camera: base64.b64encode(png_bomb()).decode()}),
        "JPEG 20000x20000": predict(images={camera: base64.b64encode(jpeg_bomb()).decode()}),
        "57 MiB list as state": predict(state=[0.5] * (LIST_BOMB_BYTES // 5)),
        "JSON 50,000 deep": HEADER.pack(len(body)) + body,
        "56 MiB of base64 as state": predict(state={"__numpy_array__": True, "data": "A" * (56 << 20), "dtype": "float32", "shape": [14]}),
        "shape [0, 2**70]": predict(state={"__numpy_array__": True, "data": "", "dtype": "float32", "shape": [0, 2**70]}),
        "70-dimension shape": predict(state={"__numpy_array__": True, "data": "AAAAAA==", "dtype": "float32", "shape": [1] * 70}),
    }


def openpi_bombs(obs: dict) -> dict[str, bytes]:
    """msgpack-numpy messages, each one bomb in an otherwise good request."""
    camera = next(iter(obs["images"]))
    array = lambda shape, data=b"": {b"__ndarray__": True, b"data": data, b"dtype": "|u1", b"shape": shape}
    return {
        "57 MiB list as state": packb(obs | {"state": [0.5] * (LIST_BOMB_BYTES // 9)}),
        "msgpack 50,000 deep": b"\x91" * DEEP + b"\xc0",
        "70-dimension shape": packb(obs | {"images": {camera: array([1] * 70, b"\0")}}),
        "image 20000x20000 declared": packb(obs | {"images": {camera: array([20000, 20000, 3])}}),
    }


class TcpClient:
    def __init__(self, port: int):
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=120)

    def ask_raw(self, data: bytes) -> dict:
        self.sock.sendall(data)
        (length,) = HEADER.unpack(self._exactly(HEADER.size))
        return json.loads(self._exactly(length))

    def ping(self) -> bool:
        return self.ask_raw(frame({"cmd": "ping"})) == {"ok": True}

    def infer(self, obs: dict) -> bool:
        wire = {"images": {k: encode_array(v) for k, v in obs["images"].items()}, "state": encode_array(obs["state"])}
        return self.ask_raw(frame({"cmd": "predict", "obs": obs | wire}))["ok"] is True

    def refused(self, bomb: bytes) -> bool:
        return self.ask_raw(bomb)["ok"] is False

    def _exactly(self, n: int) -> bytes:
        data = bytearray()
        while len(data) < n:
            chunk = self.sock.recv(n - len(data))
            if not chunk:
                raise ConnectionError("the server closed the connection")
            data += chunk
        return bytes(data)

    def close(self) -> None:
        self.sock.close()


class WebsocketClient:
    def __init__(self, port: int):
        self.port = port
        self.ws = connect(f"ws://127.0.0.1:{port}", compression=None, max_size=None, proxy=None, open_timeout=60, legacy=True)
        unpackb(self.ws.recv(timeout=60))  # the metadata

    def ping(self) -> bool:
        return self.ws.ping().wait(timeout=120)  # answered by the server's event loop

    def ask_raw(self, data: bytes) -> dict | str:
        """The reply: the map, or the text of an error frame."""
        self.ws.send(data)
        reply = self.ws.recv(timeout=120)
        return reply if isinstance(reply, str) else unpackb(reply)

    def infer(self, obs: dict) -> bool:
        return isinstance(self.ask_raw(packb(obs)), dict)

    def refused(self, bomb: bytes) -> bool:
        """An error frame, or the close a message over the size limit gets (1009, "message too big", or the connection
        reset while the message was still being sent; then reconnect)."""
        try:
            reply = self.ask_raw(bomb)
        except ConnectionClosed as closed:
            self.__init__(self.port)
            return closed.rcvd is None or closed.rcvd.code == CloseCode.MESSAGE_TOO_BIG
        return isinstance(reply, str) and reply.startswith("error: ")

    def close(self) -> None:
        self.ws.close()


CLIENTS = {"diyrobot-tcp": TcpClient, "openpi": WebsocketClient}


def _stats(values: list[float]) -> dict:
    return {"n": len(values), "p50": float(np.percentile(values, 50)), "p99": float(np.percentile(values, 99)), "max": float(max(values))}


def _probe(client, obs: dict, requests: int) -> dict:
    pings, infers, wrong = [], [], 0
    for _ in range(requests):
        t0 = time.perf_counter()
        wrong += not client.ping()
        t1 = time.perf_counter()
        wrong += not client.infer(obs)
        infers.append((time.perf_counter() - t1) * 1e3)
        pings.append((t1 - t0) * 1e3)
    return {"ping_ms": _stats(pings), "infer_ms": _stats(infers), "wrong_replies": wrong}


def _bomber(protocol: str, port: int, obs: dict, offset: int, stop, refused, not_refused) -> None:
    """One bomb client, in a process of its own (a hostile client shares nothing with the server but the machine)."""
    bombs = list((tcp_bombs(obs) if protocol == "diyrobot-tcp" else openpi_bombs(obs)).values())
    client = CLIENTS[protocol](port)
    try:
        i = offset
        while not stop.is_set():
            counter = refused if client.refused(bombs[i % len(bombs)]) else not_refused
            with counter.get_lock():
                counter.value += 1
            i += 1
    finally:
        client.close()


def run_protocol(policy: Policy, protocol: str, requests: int, client_cores: set[int] | None = None, limits: dict | None = None) -> dict:
    obs = good_obs(policy)
    bombs = tcp_bombs(obs) if protocol == "diyrobot-tcp" else openpi_bombs(obs)
    server = make_server(policy, ServeOptions(host="127.0.0.1", port=0, protocol=protocol, **(limits or {})))
    cls = CLIENTS[protocol]
    try:
        with BackgroundServer(server) as running:
            server_cores = os.sched_getaffinity(0)
            if client_cores:  # the server's threads exist now, with the server's cores; the probe and bombers get the rest
                os.sched_setaffinity(0, client_cores)
            probe = cls(running.port)
            for _ in range(3):  # warm-up
                probe.infer(obs)
            idle = _probe(probe, obs, requests)
            spawn = multiprocessing.get_context("spawn")
            stop, refused, not_refused = spawn.Event(), spawn.Value("i", 0), spawn.Value("i", 0)
            bombers = [
                spawn.Process(target=_bomber, args=(protocol, running.port, obs, k, stop, refused, not_refused), daemon=True)
                for k in (0, 1)
            ]
            for process in bombers:
                process.start()
            while refused.value + not_refused.value < 2:  # both bombers connected and refused once
                time.sleep(0.05)
            try:
                loaded = _probe(probe, obs, requests)
            finally:
                stop.set()
                for process in bombers:
                    process.join(timeout=300)
            probe.close()
            os.sched_setaffinity(0, server_cores)
    finally:
        server.service.close()
    return {"bombs": list(bombs), "idle": idle, "two_bombers": loaded, "refused": refused.value, "not_refused": not_refused.value}


def run(
    bundle: Path | None, protocols: tuple[str, ...], requests: int, threads: int, split_cores: bool = False, limits: dict | None = None
) -> dict:
    """``limits``: ServeOptions' ``max_message_bytes`` and ``read_bytes_per_s`` (default: serve's)."""
    bundle_dir = resolve_bundle(bundle)
    cores = sorted(os.sched_getaffinity(0))
    server_cores, client_cores = (set(cores[: len(cores) // 2]), set(cores[len(cores) // 2 :])) if split_cores else (set(cores), None)
    if split_cores and len(cores) < 2:
        raise SystemExit("--split-cores needs at least 2 CPUs")
    os.sched_setaffinity(0, server_cores)  # before the policy loads: ONNX Runtime's threads keep the server's cores
    try:
        policy = Policy.load(bundle_dir, threads=min(threads, len(server_cores)))
        return {
            "bundle": str(bundle_dir),
            "threads": min(threads, len(server_cores)),
            "cores": os.cpu_count(),
            "server_cores": sorted(server_cores),
            "client_cores": sorted(client_cores) if client_cores else None,
            "requests": requests,
            "limits": limits or {},
            "protocols": {p: run_protocol(policy, p, requests, client_cores, limits) for p in protocols},
        }
    finally:
        os.sched_setaffinity(0, cores)


def print_report(report: dict, console: Console) -> None:
    table = Table(
        title=f"serve under bombs, {report['bundle']} ({report['threads']} ORT threads, {report['cores']} cores, loopback, "
        f"{report['requests']} pings and inferences each"
        + (f"; server on CPUs {report['server_cores']}, clients on {report['client_cores']}" if report["client_cores"] else "")
        + (f"; {report['limits']})" if report.get("limits") else ")")
    )
    for column in ("protocol", "probe", "ping p50 ms", "ping max ms", "infer p50 ms", "infer p99 ms", "p99 / idle", "bombs refused"):
        table.add_column(column, justify="left" if column in ("protocol", "probe") else "right")
    for protocol, r in report["protocols"].items():
        idle_p99 = r["idle"]["infer_ms"]["p99"]
        for label in ("idle", "two_bombers"):
            row = r[label]
            ratio = row["infer_ms"]["p99"] / idle_p99
            ping_max = row["ping_ms"]["max"]
            ping_style = "green" if ping_max < PING_TARGET_MS else "red"
            ratio_style = "green" if ratio <= P99_TARGET_RATIO else "red"
            table.add_row(
                protocol,
                label.replace("_", " ") + (f" ({row['wrong_replies']} wrong replies)" if row["wrong_replies"] else ""),
                f"{row['ping_ms']['p50']:.1f}",
                f"[{ping_style}]{ping_max:.1f}[/]",
                f"{row['infer_ms']['p50']:.1f}",
                f"{row['infer_ms']['p99']:.1f}",
                "" if label == "idle" else f"[{ratio_style}]{ratio:.2f}x[/]",
                "" if label == "idle" else f"{r['refused']} ({r['not_refused']} not)",
            )
    console.print(table)
    console.print(f"targets: ping under {PING_TARGET_MS:g} ms, inference p99 within {P99_TARGET_RATIO:g}x idle")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--bundle", type=Path, default=None, help="bundle folder (default: the embedded one)")
    parser.add_argument("--protocol", choices=(*PROTOCOLS, "both"), default="both")
    parser.add_argument("--requests", type=int, default=50, help="pings and inferences of the probe client, each phase")
    parser.add_argument("--threads", type=int, default=min(2, os.cpu_count() or 1), help="ONNX Runtime intra-op threads")
    parser.add_argument("--split-cores", action="store_true", help="server on one half of the CPUs, clients on the other")
    parser.add_argument("--max-message-mib", type=float, default=None, help="the server's message limit (default: serve's)")
    parser.add_argument("--read-mib-per-s", type=float, default=None, help="the server's byte rate per connection (default: serve's)")
    parser.add_argument("--json", type=Path, default=None, help="also write the figures as JSON")
    args = parser.parse_args(argv)
    protocols = PROTOCOLS if args.protocol == "both" else (args.protocol,)
    limits = {}
    if args.max_message_mib is not None:
        limits["max_message_bytes"] = int(args.max_message_mib * MIB)
    if args.read_mib_per_s is not None:
        limits["read_bytes_per_s"] = args.read_mib_per_s * MIB
    report = run(args.bundle, protocols, args.requests, args.threads, args.split_cores, limits)
    print_report(report, Console())
    if args.json:
        write_json(args.json, report)


if __name__ == "__main__":
    main()
