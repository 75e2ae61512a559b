"""Which of ORT's integer matrix products are exact and fast on this CPU: the choice behind int8-tokens.

    python -m studies integer_kernels [--m 816 --k 2048 --n 4096] [--threads 2] [--rounds 3]

One product of full-range int8 values (every byte in -127..127, as per-token activations and 8-bit weights have),
as MatMulInteger with each signedness (u8 operands carry zero point 128), against the exact int64 result, and the
time of each beside an fp32 MatMul and ORT's dynamic int8 (DynamicQuantizeMatMul, float in and out) of the same
shape, in turns. On CPUs without VNNI the u8 x s8 kernels add pairs of products in saturating int16.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import onnxruntime as ort
from onnx import TensorProto, helper, numpy_helper
from rich.console import Console
from rich.table import Table

# name: (activation type, weight type, op)
KERNELS = {
    "u8 x u8": (TensorProto.UINT8, TensorProto.UINT8, "MatMulInteger"),
    "u8 x s8": (TensorProto.UINT8, TensorProto.INT8, "MatMulInteger"),
    "s8 x s8": (TensorProto.INT8, TensorProto.INT8, "MatMulInteger"),
    "fp32": (TensorProto.FLOAT, TensorProto.FLOAT, "MatMul"),
    "dynamic int8 (float in and out)": (TensorProto.FLOAT, TensorProto.INT8, "DynamicQuantizeMatMul"),
}
NUMPY = {TensorProto.UINT8: np.uint8, TensorProto.INT8: np.int8, TensorProto.FLOAT: np.float32}


def _as(values: np.ndarray, elem: int) -> np.ndarray:
    """Signed values -127..127 in an operand of type ``elem`` (unsigned: shifted by the zero point 128)."""
    if elem == TensorProto.UINT8:
        return (values.astype(np.int16) + 128).astype(np.uint8)
    return values.astype(NUMPY[elem])


def session(name: str, m: int, k: int, n: int, weights: np.ndarray, threads: int) -> ort.InferenceSession:
    a_type, w_type, op = KERNELS[name]
    inits = [numpy_helper.from_array(_as(weights, w_type), "w")]
    inputs = ["x", "w"]
    if op == "MatMulInteger":
        for side, elem in (("x_zero", a_type), ("w_zero", w_type)):
            inits.append(numpy_helper.from_array(np.array(128 if elem == TensorProto.UINT8 else 0, NUMPY[elem]), side))
        inputs += ["x_zero", "w_zero"]
    elif op == "DynamicQuantizeMatMul":
        inits.append(numpy_helper.from_array(np.full(n, 0.01, np.float32), "w_scale"))
        inputs.append("w_scale")
    node = helper.make_node(op, inputs, ["y"], domain="com.microsoft" if op == "DynamicQuantizeMatMul" else "")
    out_type = TensorProto.INT32 if op == "MatMulInteger" else TensorProto.FLOAT
    graph = helper.make_graph(
        [node], name, [helper.make_tensor_value_info("x", a_type, [m, k])], [helper.make_tensor_value_info("y", out_type, [m, n])], inits
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17), helper.make_opsetid("com.microsoft", 1)])
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    return ort.InferenceSession(model.SerializeToString(), options, providers=["CPUExecutionProvider"])


def study(m: int = 816, k: int = 2048, n: int = 4096, threads: int = 2, rounds: int = 3, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    weights, values = rng.integers(-127, 128, (k, n)), rng.integers(-127, 128, (m, k))
    exact = values @ weights
    report = {"shape": [m, k, n], "threads": threads, "rounds": rounds, "kernels": {}}
    sessions, feeds = {}, {}
    for name, (a_type, _, op) in KERNELS.items():
        sessions[name] = session(name, m, k, n, weights, threads)
        feeds[name] = {"x": _as(values, a_type) if op == "MatMulInteger" else rng.standard_normal((m, k)).astype(np.float32)}
        entry = report["kernels"][name] = {"ms": []}
        if op == "MatMulInteger":
            entry["max_abs_diff_from_exact"] = int(np.abs(sessions[name].run(None, feeds[name])[0].astype(np.int64) - exact).max())
    for _ in range(rounds):  # in turns, so a change in the machine's speed reaches every kernel alike
        for name, s in sessions.items():
            start = time.perf_counter()
            s.run(None, feeds[name])
            report["kernels"][name]["ms"].append((time.perf_counter() - start) * 1e3)
    fp32 = float(np.median(report["kernels"]["fp32"]["ms"]))
    for entry in report["kernels"].values():
        entry["median_ms"] = float(np.median(entry["ms"]))
        entry["fp32_over_this"] = fp32 / entry["median_ms"]
    return report


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m studies integer_kernels", description=__doc__.splitlines()[0])
    parser.add_argument("--m", type=int, default=816)
    parser.add_argument("--k", type=int, default=2048)
    parser.add_argument("--n", type=int, default=4096)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--rounds", type=int, default=3)
    args = parser.parse_args(argv)
    report = study(args.m, args.k, args.n, args.threads, args.rounds)
    table = Table(title=f"({args.m} x {args.k}) @ ({args.k} x {args.n}), {args.threads} thread(s), {args.rounds} rounds in turns")
    for column in ("kernel", "max |error| vs exact", "median ms", "fp32 / kernel"):
        table.add_column(column, justify="left" if column == "kernel" else "right")
    for name, entry in report["kernels"].items():
        error = entry.get("max_abs_diff_from_exact")
        table.add_row(name, "-" if error is None else str(error), f"{entry['median_ms']:.1f}", f"{entry['fp32_over_this']:.2f}x")
    Console().print(table)


if __name__ == "__main__":
    main()
