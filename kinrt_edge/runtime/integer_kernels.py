"""Which of ONNX Runtime's 8-bit products this CPU computes exactly, and how fast: a one-time probe, cached.

int8-tokens' products (export/per_token.py) take u8 activations with zero point 128; the weights can go in as u8 with
zero point 128 (u8 x u8) or as s8 with zero point 0 (u8 x s8, the same values less 128). Both are exact integers on
paper; which one a CPU computes exactly, and faster, is decided by the kernel ONNX Runtime's MLAS picks for it
(onnxruntime/core/mlas/lib/platform.cpp, MLAS_PLATFORM::MLAS_PLATFORM, and qgemm.h's MlasGemmQuantGetDispatch):

- x86-64 with AVX2 (or AVX-512 core) but no VNNI: u8 x s8 runs MlasGemmU8S8KernelAvx2 / ...Avx512Core, which
  multiply with vpmaddubsw, whose int16 sums of two products saturate (255 * 127 * 2 > 32767); u8 x u8 runs its own
  kernel (MlasGemmU8U8DispatchAvx2, 16-bit operands into vpmaddwd's int32 sums): exact. MLAS itself tells the two
  apart by `GemmU8U8Dispatch != GemmU8S8Dispatch` (MlasPlatformU8S8Overflow, used by ORT's quantizer for reduce_range).
- x86-64 with AVX-VNNI, AVX-512 VNNI or AMX-INT8: u8 x s8 runs vpdpbusd (MlasGemmU8S8KernelAvxVnni / ...Avx512Vnni)
  or AMX tiles (MlasGemmU8S8DispatchAmx), int32 sums: exact and faster than u8 x u8, which stays on its AVX2/AVX-512
  kernel (figures: ``python -m studies integer_kernels``, BENCHMARKS.md).
- ARM64 with the dot-product instructions (HWCAP asimddp): u8 x u8 and u8 x s8 are one kernel,
  MlasGemmU8X8DispatchUdot (UDOT into int32; signed B is bit-flipped to unsigned and its zero point moved while
  packing), and with I8MM both are MlasGemmU8X8DispatchUmmla: exact, and the same speed, so the stored unsigned form
  is kept (no rewrite at load). Without dot product, u8 x s8 is MlasGemmX8S8DispatchNeon (widening multiplies):
  the probe decides.

The probe: one full-range product (every byte at an extreme on half the rows and columns, the rest uniform) through
com.microsoft MatMulIntegerToFloat with each weight form, the graph's own op, against the exact int64 result, each
timed (the best of interleaved rounds, one thread: on a busy machine a round's time is the kernel's plus
whatever preempted it, and the best is the kernel's own). It is cached per machine (CPU model and flags) and onnxruntime
version in a small JSON under the user's cache folder; a cache that cannot be read is ignored and rewritten.
"""

from __future__ import annotations

import json
import os
import platform
import time
from pathlib import Path

import numpy as np
import onnxruntime as ort

from kinrt_edge.core.fsio import write_json

UNSIGNED_PRODUCT, SIGNED_PRODUCT = "u8 x u8", "u8 x s8"
PRODUCTS = (UNSIGNED_PRODUCT, SIGNED_PRODUCT)
# (rows, K, columns): K = 512 keeps every exact sum (<= 512 * 128 * 127) below 2^24, so float outputs hold them exactly;
# 33 M multiply-adds, a few ms: large enough that the kernels' speeds, not the call overhead, are timed (a smaller
# product timed both forms alike; studies/optimizations/integer_products.py measures the sizes)
PROBE_SHAPE = (128, 512, 512)
PROBE_ROUNDS = 12
# CPU flags that decide MLAS's 8-bit kernels (x86 /proc/cpuinfo "flags", ARM64 "Features"): recorded with the probe
KERNEL_FLAGS = ("avx2", "avx512bw", "avx512_vnni", "avx_vnni", "avx_vnni_int8", "amx_int8", "amx_tile", "asimddp", "i8mm")
CACHE_VERSION = 1


def cpu_info() -> tuple[str, list[str]]:
    """(CPU model, the KERNEL_FLAGS it has) from /proc/cpuinfo; the platform's processor name elsewhere."""
    model, flags = None, set()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                key, _, value = line.partition(":")
                key = key.strip().lower()
                if key == "model name" and model is None:
                    model = value.strip()
                elif key in ("flags", "features"):
                    flags |= set(value.split())
    except OSError:
        pass
    return model or platform.processor() or platform.machine(), [f for f in KERNEL_FLAGS if f in flags]


def machine_key() -> str:
    """What a cached probe is valid for: this CPU (model and kernel flags), its architecture and onnxruntime."""
    model, flags = cpu_info()
    return f"{platform.machine()} | {model} | {' '.join(flags) or 'no VNNI/AMX/dot-product flags'} | onnxruntime {ort.__version__}"


def cache_path() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "kinrt-edge" / "integer_kernels.json"


def _operands(seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """u8 activations (zero point 128) and u8 weights (zero point 128), bytes 1..255 as int8-tokens makes them, with
    half the rows and columns at the extremes 1 and 255: pairs of 255 * 127 saturate pmaddubsw-style int16 sums."""
    m, k, n = PROBE_SHAPE
    rng = np.random.default_rng(seed)
    a, b = rng.integers(1, 256, (m, k), dtype=np.uint8), rng.integers(1, 256, (k, n), dtype=np.uint8)
    a[: m // 2] = rng.choice(np.array([1, 255], np.uint8), (m // 2, k))
    b[:, : n // 2] = rng.choice(np.array([1, 255], np.uint8), (k, n // 2))
    return a, b


def product_model(weights: np.ndarray) -> bytes:
    """MatMulIntegerToFloat(a u8 with zero point 128, weights, scales 1): u8 weights get zero point 128, s8 none."""
    from onnx import TensorProto, helper, numpy_helper  # the probe runs for int8-tokens bundles only

    m, k, n = PROBE_SHAPE
    inputs = ["a", "b", "one", "one", "zero_point"] + (["zero_point"] if weights.dtype == np.uint8 else [])
    initializers = [
        numpy_helper.from_array(weights, "b"),
        numpy_helper.from_array(np.array(1.0, np.float32), "one"),
        numpy_helper.from_array(np.array(128, np.uint8), "zero_point"),
    ]
    graph = helper.make_graph(
        [helper.make_node("MatMulIntegerToFloat", inputs, ["y"], domain="com.microsoft")],
        "integer_kernel_probe",
        [helper.make_tensor_value_info("a", TensorProto.UINT8, [m, k])],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, [m, n])],
        initializers,
    )
    opsets = [helper.make_opsetid("", 17), helper.make_opsetid("com.microsoft", 1)]
    return helper.make_model(graph, opset_imports=opsets, ir_version=8).SerializeToString()


def run_probe(rounds: int = PROBE_ROUNDS) -> dict:
    """Each weight form's max |error| against the exact int64 product and its best time (ms, one thread)."""
    a, b = _operands()
    exact = (a.astype(np.int64) - 128) @ (b.astype(np.int64) - 128)
    opts = ort.SessionOptions()
    opts.intra_op_num_threads, opts.inter_op_num_threads, opts.log_severity_level = 1, 1, 3
    weights = {UNSIGNED_PRODUCT: b, SIGNED_PRODUCT: (b.astype(np.int16) - 128).astype(np.int8)}
    sessions = {name: ort.InferenceSession(product_model(v), opts, providers=["CPUExecutionProvider"]) for name, v in weights.items()}
    result = {
        name: {"max_abs_error": int(np.abs(s.run(None, {"a": a})[0].astype(np.int64) - exact).max()), "ms": []}
        for name, s in sessions.items()
    }
    for _ in range(rounds):  # in turns: a change in the machine's load reaches both alike
        for name, s in sessions.items():
            start = time.perf_counter()
            s.run(None, {"a": a})
            result[name]["ms"].append((time.perf_counter() - start) * 1e3)
    model, flags = cpu_info()
    return {
        "cpu": model,
        "flags": flags,
        "onnxruntime": ort.__version__,
        "shape": list(PROBE_SHAPE),
        "products": {name: {"max_abs_error": r["max_abs_error"], "best_ms": min(r["ms"])} for name, r in result.items()},
    }


def _valid(entry) -> bool:
    """A probe of this version's product (another shape: measured again) with every figure in place."""
    try:
        return entry["shape"] == list(PROBE_SHAPE) and all(
            int(entry["products"][p]["max_abs_error"]) >= 0 and float(entry["products"][p]["best_ms"]) > 0 for p in PRODUCTS
        )
    except (KeyError, TypeError, ValueError):
        return False


def read_cache(path: Path) -> dict:
    """The cached probes by machine key; {} when the file is missing or not a cache this version wrote."""
    try:
        payload = json.loads(path.read_text())
    except (OSError, ValueError):
        return {}
    if not isinstance(payload, dict) or payload.get("version") != CACHE_VERSION or not isinstance(payload.get("probes"), dict):
        return {}
    return {key: entry for key, entry in payload["probes"].items() if _valid(entry)}


def probe(path: Path | None = None, refresh: bool = False) -> dict:
    """This machine's probe: from the cache, else run once and cached (other machines' entries kept: a home folder can
    be shared between computers). A cache that cannot be written (read-only home) costs a probe per load, no error."""
    path = cache_path() if path is None else Path(path)
    key = machine_key()
    probes = read_cache(path)
    if not refresh and key in probes:
        return {**probes[key], "cached": str(path)}
    probes[key] = run_probe()
    try:
        write_json(path, {"version": CACHE_VERSION, "probes": probes})
    except OSError:
        pass
    return {**probes[key], "cached": None}
