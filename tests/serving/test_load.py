"""Several clients at once on the loopback (bounded: 4 clients x 8 requests): every request answered with its own
chunk, never two inferences at a time, p50/p99 round trip reported."""

from __future__ import annotations

import threading
from concurrent.futures import ThreadPoolExecutor

import numpy as np
from serving_helpers import observation, serving

from kinrt_edge.runtime.remote_policy import RemotePolicy

CLIENTS, REQUESTS = 4, 8


class Watched:
    """The real policy, counting how many inferences run at once."""

    def __init__(self, policy):
        self.policy, self.manifest = policy, policy.manifest
        self.active = self.most = self.calls = 0
        self._lock = threading.Lock()

    def infer(self, *args, **kwargs):
        with self._lock:
            self.active += 1
            self.calls += 1
            self.most = max(self.most, self.active)
        try:
            return self.policy.infer(*args, **kwargs)
        finally:
            with self._lock:
                self.active -= 1


def test_parallel_clients_are_served_one_inference_at_a_time_each_its_own_answer(tiny_policy, capsys):
    observations = [observation(tiny_policy, c) for c in range(CLIENTS)]
    expected = {(c, r): tiny_policy.infer(*observations[c], seed=100 * c + r).actions for c in range(CLIENTS) for r in range(REQUESTS)}
    watched = Watched(tiny_policy)
    start = threading.Barrier(CLIENTS)

    def client(c: int) -> list[tuple[int, np.ndarray, float]]:
        remote = RemotePolicy(f"ws://127.0.0.1:{port}", timeout_s=60)
        try:
            start.wait(timeout=60)
            out = []
            for r in range(REQUESTS):
                reply = remote.infer(*observations[c], seed=100 * c + r)
                out.append((r, reply.actions, reply.timings_ms["round_trip"]))
            return out
        finally:
            remote.close()

    with serving(watched) as port, ThreadPoolExecutor(CLIENTS) as pool:
        futures = [pool.submit(client, c) for c in range(CLIENTS)]
        results = {c: f.result(timeout=300) for c, f in enumerate(futures)}  # a failed request raises here
    failures = [(c, r) for c, rows in results.items() for r, actions, _ in rows if not np.allclose(actions, expected[c, r], atol=1e-6)]
    assert failures == []  # each client got the chunk of its own observation and seed, not another's
    assert sum(len(rows) for rows in results.values()) == CLIENTS * REQUESTS == watched.calls
    assert watched.most == 1  # never two inferences interleaved
    round_trips = [ms for rows in results.values() for *_, ms in rows]
    with capsys.disabled():
        p50, p99 = np.percentile(round_trips, [50, 99])
        print(f"\nload: {CLIENTS} clients x {REQUESTS} requests, 0 failed; round trip p50 {p50:.1f} ms, p99 {p99:.1f} ms (tiny bundle)")
