"""Expert sessions sharing the bundle's common weights (add_initializer) vs not: peak RSS and speed.

Peak RSS needs a fresh process per variant: `study_sharing` runs `python -m studies optimizations BUNDLE --rss VARIANT ...`,
which calls `rss_probe` and prints its result as the last stdout line.
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort

from export.quantize import prepare_for_quantization
from kinrt_edge.bench.observations import observation
from kinrt_edge.bench.probe import peak_rss_mb
from kinrt_edge.core.graph_io import PREFIX_OUTPUTS, expert_feed
from kinrt_edge.core.manifest import Manifest
from kinrt_edge.runtime.bundle import load_bundle
from kinrt_edge.runtime.policy import session_options
from studies.optimizations.timing import Inputs, interleaved, open_session

SHARING_VARIANTS = ("default", "shared", "shared+no-prepack", "separate+shared", "separate+shared+no-prepack")
EXPERT_COUNTS = ("one", "all")
BUNDLE_SHARED_FILE = "experts_shared.data"  # where export/bundle_writer.py stores the weights every expert graph reads

_KEEP_ALIVE: list = []  # ORT reads the user's buffers: the mappings and OrtValues must outlive the sessions that read them


def study_sharing(bundle: Path, threads: int, rounds: int, **_) -> dict:
    """Peak RSS with one vs all experts and expert run time, each variant in its own process.

    shared: the expert sessions get the common weights from one read-only mapping (add_initializer).
    separate: graphs rewritten (export/quantize.py) so MatMuls read the shared tensors directly,
    with no Transpose/Concat that ORT would fold into a per-session copy. no-prepack: ORT keeps
    no per-session packed copy of the weights (its container for sharing packed weights across
    sessions is not in the Python API).

    Returns {variant}: each one and all (rss_probe's result), all_over_one; and speed (interleaved default vs fully shared).
    """
    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        _write_separate_graphs(load_bundle(bundle, verify=False), Path(tmp))
        for variant in SHARING_VARIANTS:
            runs = {}
            for experts in EXPERT_COUNTS:
                cmd = [
                    sys.executable,
                    "-m",
                    "studies.optimizations",
                    str(bundle),
                    "--rss",
                    variant,
                    "--rss-experts",
                    experts,
                    "--threads",
                    str(threads),
                    "--rss-graphs",
                    tmp,
                ]
                result = subprocess.run(cmd, capture_output=True, text=True, check=True)
                runs[experts] = json.loads(result.stdout.strip().splitlines()[-1])
            out[variant] = {**runs, "all_over_one": runs["all"]["peak_rss_mb"] / runs["one"]["peak_rss_mb"]}
        out["speed"] = _sharing_speed(bundle, Path(tmp), threads, rounds)
    return out


def _sharing_speed(bundle: Path, separate_dir: Path, threads: int, rounds: int) -> dict:
    """Expert graph 0 as the default runtime loads it vs fully shared (separate + shared + no prepacking), interleaved."""
    inputs = Inputs(bundle, threads)
    opts = session_options(threads)
    opts.add_session_config_entry("session.disable_prepacking", "1")
    values = _mapped_values(json.loads((separate_dir / "shared.json").read_text()), separate_dir)
    for name, value in values.items():
        opts.add_initializer(name, value)
    _KEEP_ALIVE.append(values)
    shared = ort.InferenceSession(str(separate_dir / "expert_0.onnx"), opts, providers=["CPUExecutionProvider"])
    default = open_session(inputs.expert_path, threads)
    feed = inputs.expert_feed
    return interleaved({"default": lambda: default.run(None, feed), "separate+shared+no-prepack": lambda: shared.run(None, feed)}, rounds)


def rss_probe(bundle: Path, variant: str, experts: str, threads: int, separate_dir: Path) -> dict:
    """One process: prefix + expert sessions as `variant` says, each run twice (steady state); peak RSS.

    Sessions are built by hand, not through Policy, so that each variant's options apply to the expert sessions only.
    """
    m = load_bundle(bundle, verify=False)
    separate = variant.startswith("separate")
    graphs = [separate_dir / f"expert_{k}.onnx" if separate else m.path(g.file) for k, g in enumerate(m.experts)]
    table = json.loads((separate_dir / "shared.json").read_text()) if separate else _bundle_shared_table(m)
    shared = _mapped_values(table, separate_dir if separate else m.root) if "shared" in variant else {}
    prefix = open_session(m.path(m.prefix.file), threads)
    sessions = []
    for path in graphs[: 1 if experts == "one" else None]:
        opts = session_options(threads)
        if variant.endswith("no-prepack"):
            opts.add_session_config_entry("session.disable_prepacking", "1")
        for name, value in shared.items():
            opts.add_initializer(name, value)
        sessions.append(ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"]))
    o = observation(0, m.camera_names, m.state_stats)
    feed = m.transform().prefix_inputs(o.images, o.prompt, o.state)
    noise = np.random.default_rng(0).standard_normal((m.horizon, m.action_dim)).astype(np.float32)
    times = []
    for s in sessions:
        for _ in range(2):  # ORT allocates a session's planned memory pattern on its second run
            k, v, mask, _, _ = prefix.run(list(PREFIX_OUTPUTS), feed)
            t = time.perf_counter()
            s.run(None, expert_feed(noise, k, v, mask))
            times.append((time.perf_counter() - t) * 1e3)
    return {"peak_rss_mb": peak_rss_mb(), "expert_run_ms": times, "shared_tensors": len(shared)}


def _bundle_shared_table(m: Manifest) -> dict:
    """name -> [file, offset, length, dtype, shape] of the tensors expert graphs read from the bundle's shared file."""
    model = onnx.load(str(m.path(m.experts[0].file)), load_external_data=False)
    table = {}
    for t in model.graph.initializer:
        where = {e.key: e.value for e in t.external_data}
        if where.get("location") == BUNDLE_SHARED_FILE:
            dtype = np.dtype(onnx.helper.tensor_dtype_to_np_dtype(t.data_type)).str
            table[t.name] = [BUNDLE_SHARED_FILE, int(where["offset"]), int(where["length"]), dtype, list(t.dims)]
    return table


def _write_separate_graphs(m: Manifest, out: Path) -> None:
    """The expert graphs with weights MatMul-ready (quantize's exact rewrite), common tensors in shared.bin."""
    models = [prepare_for_quantization(onnx.load(str(m.path(g.file)))) for g in m.experts]
    arrays = [{t.name: onnx.numpy_helper.to_array(t) for t in model.graph.initializer} for model in models]
    common = [n for n, a in arrays[0].items() if a.nbytes >= 1024 and all(n in o and np.array_equal(o[n], a) for o in arrays[1:])]
    table, offset = {}, 0
    with open(out / "shared.bin", "wb") as f:
        for name in common:
            a = np.ascontiguousarray(arrays[0][name])
            pad = (-offset) % 4096  # page-aligned, so each tensor maps onto whole pages
            f.write(b"\0" * pad)
            offset += pad
            f.write(a.tobytes())
            table[name] = ["shared.bin", offset, a.nbytes, a.dtype.str, list(a.shape)]
            offset += a.nbytes
    (out / "shared.json").write_text(json.dumps(table))
    for k, model in enumerate(models):
        onnx.save(model, str(out / f"expert_{k}.onnx"), save_as_external_data=True, location=f"expert_{k}.data", size_threshold=1024)


def _mapped_values(table: dict, root: Path) -> dict:
    """OrtValues over one read-only mapping per file: every session reads the same pages."""
    maps: dict[str, np.memmap] = {}
    values = {}
    for name, (file, offset, length, dtype, shape) in table.items():
        mapped = maps.setdefault(file, np.memmap(root / file, dtype=np.uint8, mode="r"))
        array = np.frombuffer(mapped, dtype=np.dtype(dtype), count=length // np.dtype(dtype).itemsize, offset=offset).reshape(shape)
        values[name] = ort.OrtValue.ortvalue_from_numpy(array)
    _KEEP_ALIVE.extend(maps.values())
    return values
