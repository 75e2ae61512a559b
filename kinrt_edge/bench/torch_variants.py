"""torch eager under each thread policy, each in its own worker process, driven from the bench's rounds.

libgomp (the OpenMP runtime torch's CPU wheels ship) reads OMP_WAIT_POLICY and GOMP_SPINCOUNT once, in
its constructor when torch is imported, and OpenMP has no call that changes the wait policy afterwards;
only the thread count switches in-process (torch.set_num_threads). So every policy gets a fresh process
started with its own environment, which loads the checkpoint once and then infers on request: the bench
sends it the very observations the other backends get, in the same interleaved rounds, and the worker
times each `infer` with the same wall clock the in-process backends get (the pipe is outside the figure).

    passive   OMP_WAIT_POLICY=PASSIVE, N threads (idle threads sleep at once)
    default   no OMP_WAIT_POLICY / GOMP_SPINCOUNT: libgomp's own spin-then-sleep, N threads
    single    torch.set_num_threads(1): no pool at all

Protocol (parent <-> `python -m kinrt_edge.bench.torch_variants`): pickles on the child's stdin/stdout;
the child moves its own stdout to stderr first, so a stray print from a library cannot corrupt a reply.
"""

from __future__ import annotations

import os
import pickle
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from kinrt_edge.core.errors import ConfigError, KinRTError

TORCH_POLICIES = ("passive", "default", "single")
_STRIPPED = ("OMP_WAIT_POLICY", "GOMP_SPINCOUNT")  # every policy states these itself
DESCRIBE = {
    "passive": "OMP_WAIT_POLICY=PASSIVE, N threads",
    "default": "libgomp's default (no OMP_WAIT_POLICY), N threads",
    "single": "torch.set_num_threads(1)",
}


def parse_policies(text: str | None) -> tuple[str, ...]:
    """`--torch-policies passive,default,single` -> the policies in that order; unknown names refused."""
    if text is None:
        return TORCH_POLICIES
    names = [n.strip() for n in text.split(",") if n.strip()]
    unknown = [n for n in names if n not in TORCH_POLICIES]
    if unknown or not names:
        raise ConfigError(f"--torch-policies {text!r}: unknown {unknown or 'empty list'}; choose from {', '.join(TORCH_POLICIES)}")
    if len(set(names)) != len(names):
        raise ConfigError(f"--torch-policies {text!r}: each policy at most once")
    return tuple(names)


def policy_env(policy: str, threads: int, base: dict | None = None) -> tuple[dict, int]:
    """(child environment, torch threads) of a policy; `base` defaults to this process's environment."""
    env = {k: v for k, v in (os.environ if base is None else base).items() if k not in _STRIPPED}
    if policy == "passive":
        env["OMP_WAIT_POLICY"] = "PASSIVE"
        return env, threads
    if policy == "default":
        return env, threads
    if policy == "single":
        return env, 1
    raise ConfigError(f"unknown torch policy {policy!r}; choose from {', '.join(TORCH_POLICIES)}")


class TorchWorker:
    """The parent's handle on one policy's worker: `infer` as a policy has it, plus `timed_infer`."""

    def __init__(self, policy: str, checkpoint: Path, threads: int, steps: int):
        env, self.threads = policy_env(policy, threads)
        self.policy = policy
        self._stderr = tempfile.TemporaryFile()  # torch's warnings, read back only if the worker fails
        cmd = [sys.executable, "-m", "kinrt_edge.bench.torch_variants", str(checkpoint), str(self.threads), str(steps)]
        self._proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=self._stderr, env=env)
        hello = self._receive()
        self.child: dict = hello["child"]  # what the worker itself sees: its environment, torch's thread count
        self.cfg, self.steps = hello["cfg"], hello["steps"]
        self.camera_names, self.state_stats, self.action_stats = hello["cameras"], hello["state_stats"], hello["action_stats"]

    def timed_infer(self, images, prompt, state, seed=None, expert=None):
        """(wall ms around the worker's own `infer`, its PolicyOutput)."""
        self._send(("infer", images, prompt, state, seed, expert))
        reply = self._receive()
        return reply["ms"], reply["output"]

    def infer(self, images, prompt, state, seed=None, expert=None):
        return self.timed_infer(images, prompt, state, seed, expert)[1]

    def close(self) -> None:
        if self._proc.poll() is None:
            try:
                self._send(("exit",))
                self._proc.wait(timeout=30)
            except (KinRTError, subprocess.TimeoutExpired):
                self._proc.kill()
                self._proc.wait()
        self._stderr.close()

    def _send(self, message) -> None:
        try:
            pickle.dump(message, self._proc.stdin, protocol=pickle.HIGHEST_PROTOCOL)
            self._proc.stdin.flush()
        except (BrokenPipeError, OSError) as err:
            raise self._failed(f"could not reach it ({err})") from err

    def _receive(self) -> dict:
        try:
            reply = pickle.load(self._proc.stdout)
        except (EOFError, pickle.UnpicklingError) as err:
            raise self._failed("it exited") from err
        if reply.get("error"):
            raise KinRTError(f"torch worker ({self.policy}): {reply['error']}")
        return reply

    def _failed(self, what: str) -> KinRTError:
        self._proc.poll()
        self._stderr.seek(0)
        tail = (self._stderr.read().decode(errors="replace").strip().splitlines() or ["(no output)"])[-1]
        return KinRTError(f"torch worker ({self.policy}): {what}, exit status {self._proc.returncode}: {tail}")


def _openmp_library() -> str | None:
    """The OpenMP runtime mapped into this process (libgomp for torch's CPU wheels), from /proc/self/maps."""
    try:
        with open("/proc/self/maps") as f:
            names = {Path(line.split()[-1]).name for line in f if "omp" in line.rsplit("/", 1)[-1]}
    except OSError:
        return None
    return ", ".join(sorted(names)) or None


def serve(checkpoint: str, threads: int, steps: int) -> None:
    """The child: load, say hello, then answer requests until "exit" or end of input."""
    replies = os.fdopen(os.dup(1), "wb")
    os.dup2(2, 1)  # from here on, anything printed to fd 1 lands in stderr, not in the protocol
    requests = sys.stdin.buffer
    send = lambda obj: (pickle.dump(obj, replies, protocol=pickle.HIGHEST_PROTOCOL), replies.flush())
    try:
        from kinrt_edge.plugins import training_side

        side = training_side("the torch backend")  # imports torch: libgomp reads its environment now
        policy = side.torch_policy(checkpoint, steps=steps, threads=threads)
        child = {
            **side.torch_settings(),  # torch version, torch.get_num_threads() as loaded
            "pid": os.getpid(),
            "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY"),
            "gomp_spincount": os.environ.get("GOMP_SPINCOUNT"),
            "openmp_library": _openmp_library(),
        }
        send(
            {
                "child": child,
                "cfg": policy.cfg.to_dict(),
                "steps": policy.steps,
                "cameras": tuple(policy.cfg.camera_names),
                "state_stats": policy.ckpt.state_stats,
                "action_stats": policy.ckpt.action_stats,
            }
        )
    except Exception as err:  # the parent reports it as the worker's failure
        send({"error": f"loading {checkpoint}: {type(err).__name__}: {err}"})
        return
    while True:
        try:
            message = pickle.load(requests)
        except EOFError:  # the parent went away
            return
        if message[0] == "exit":
            return
        _, images, prompt, state, seed, expert = message
        try:
            t = time.perf_counter()
            out = policy.infer(images, prompt, state, seed=seed, expert=expert)
            ms = (time.perf_counter() - t) * 1e3
        except Exception as err:
            send({"error": f"{type(err).__name__}: {err}"})
            continue
        send({"ms": ms, "output": out})


if __name__ == "__main__":
    serve(sys.argv[1], int(sys.argv[2]), int(sys.argv[3]))
