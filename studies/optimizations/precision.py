"""Which int8 keeps a trained bundle's actions: each variant's fidelity on synthetic observations and on held-out frames.

    python -m studies precision BUNDLE --data HELDOUT [--samples 64] [--variants a,b,...] [--json out.json]

Every variant is made by `quantize_bundle` with the gate off, then compared with the fp32 bundle (`fidelity.compare`:
max action error with the fp32 expert forced, in % of the action range, and router agreement) on two sets of the same
size: the seeded synthetic observations the gate uses by default, and frames of a recorded demonstration set with
the bundle's own prompts (`dataset_observations`). The fp32 router's top-two margin on each set says how close to a
tie its choices are there. Variants (VARIANTS): the exporter's methods, and what was measured against them:

  int8                dynamic, as exported: 7-bit weights per channel, activations per tensor, router fp32
  int8-8bit           the same with full 8-bit weights (u8 x s8 sums saturate in int16 on CPUs without VNNI)
  int8-experts        int8 in the expert graphs only, the prefix fp32 (its 8-bit twin: int8-8bit-experts)
  int8-llm-fp32       int8 in the ViT and the experts, the prefix LLM fp32
  int8-prefix         int8 in the prefix graph only, the experts fp32
  int8-weights        the exporter's weight-only method (MatMulNBits; export/quantize.py)
  int8-blocks         the same with int8 compute in the prefix too (ACCURACY_LEVEL 4 everywhere: activations
                      quantized per block of 32 inside the kernel)
  int4                the exporter's 4-bit weight-only method (prefix fp32 arithmetic, experts int8)
  int4-blocks         4-bit weights, int8 compute everywhere (ACCURACY_LEVEL 4 in the prefix too)
  int8-tokens         the exporter's per-token method (export/per_token.py: one activation scale per row, 8-bit
                      weights, in the prefix graph); int8-tokens-everywhere: in the expert graphs too
  static              static QDQ int8 calibrated on other frames of the same set (MinMax; static-percentile: the
                      99.999th percentile), per-channel 7-bit weights; static-experts: the expert graphs only
Static variants are checked without the merged expert graph: QDQ names each activation's scale after its tensor, and
scales calibrated per expert collide under one name when the experts are merged.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import tempfile
from pathlib import Path

import numpy as np
import onnx
from rich.console import Console
from rich.table import Table

import export.quantize as quantize
from kinrt_edge.bench import fidelity
from kinrt_edge.bench.dataset_observations import dataset_observations
from kinrt_edge.bench.observations import observation
from kinrt_edge.core.fsio import write_json
from kinrt_edge.runtime.policy import Policy

VARIANTS = {
    # name: (method, bits of the dynamic weights | the static calibration | the weight-only compute | the graphs int8-tokens
    # quantizes, which graphs take int8)
    "int8": ("int8", "7-bit", "all"),
    "int8-8bit": ("int8", "8-bit", "all"),
    "int8-experts": ("int8", "7-bit", "experts"),
    "int8-8bit-experts": ("int8", "8-bit", "experts"),
    "int8-llm-fp32": ("int8", "7-bit", "vit+experts"),
    "int8-prefix": ("int8", "7-bit", "prefix"),
    "int8-weights": ("int8-weights", None, "all"),
    "int8-blocks": ("int8-weights", "int8 compute", "all"),
    "int4": ("int4", None, "all"),
    "int4-blocks": ("int4", "int8 compute", "all"),
    "int8-tokens": ("int8-tokens", ("prefix",), "all"),
    "int8-tokens-everywhere": ("int8-tokens", ("prefix", "expert"), "all"),
    "static": ("int8", "MinMax", "all"),
    "static-percentile": ("int8", "Percentile", "all"),
    "static-experts": ("int8", "MinMax", "experts"),
}
DEFAULT_VARIANTS = ("int8", "int8-8bit", "int8-experts", "int8-weights", "static")
DYNAMIC = quantize._dynamic  # the exporter's dynamic quantization, before any patching
INT8_COMPUTE = {"prefix": 4, "expert": 4}  # MatMulNBits accuracy_level 4: activations in int8 per block of 32
CALIBRATION_SEED = 1  # the frames static int8 calibrates on; the compared ones are drawn with seed 0


def router_margins(policy: Policy, observations) -> np.ndarray:
    """The fp32 router's top-two probability margin on each observation."""
    margins = []
    for o in observations:
        probs = np.sort(policy.infer(o.images, o.prompt, o.state, seed=o.seed).router_probs.ravel())
        margins.append(float(probs[-1] - probs[-2]))
    return np.array(margins)


def _is_prefix(model: onnx.ModelProto) -> bool:
    return any(i.name == "images" for i in model.graph.input)


def _weight_matmuls(model: onnx.ModelProto) -> list[str]:
    weights = {t.name for t in model.graph.initializer}
    return [n.name for n in model.graph.node if n.op_type == "MatMul" and n.input[1] in weights]


def _keep(where: str, vit_matmuls: int):
    """keep_fp32 widened to the graphs (or the prefix LLM's layers) that stay fp32 in this variant."""
    base = quantize.keep_fp32

    def keep(model: onnx.ModelProto, action_dim: int) -> list[str]:
        kept = base(model, action_dim)
        if _is_prefix(model) and where in ("experts", "vit+experts"):
            matmuls = _weight_matmuls(model)
            kept += matmuls if where == "experts" else matmuls[vit_matmuls:]  # the ViT's come first in the graph
        elif not _is_prefix(model) and where == "prefix":
            kept += _weight_matmuls(model)
        return kept

    return keep


def _static(calibration: str, prefix_feeds: list[dict], expert_feeds: list[dict]):
    from onnxruntime.quantization import CalibrationDataReader, CalibrationMethod, QuantFormat, QuantType, quantize_static

    class Feeds(CalibrationDataReader):
        def __init__(self, feeds):
            self.feeds = iter(feeds)

        def get_next(self):
            return next(self.feeds, None)

    def run(model: onnx.ModelProto, dst: Path, excluded: list[str]) -> None:
        names = {i.name for i in model.graph.input}
        feeds = prefix_feeds if _is_prefix(model) else [{k: v for k, v in f.items() if k in names} for f in expert_feeds]
        prepared = dst.with_name(dst.stem + ".prepared.onnx")
        onnx.save(model, str(prepared), save_as_external_data=True, location=prepared.name + ".data")
        quantize_static(
            prepared,
            dst,
            Feeds(feeds),
            quant_format=QuantFormat.QDQ,
            op_types_to_quantize=quantize.QUANTIZED_OPS,
            per_channel=True,
            reduce_range=True,
            activation_type=QuantType.QUInt8,
            weight_type=QuantType.QInt8,
            nodes_to_exclude=excluded,
            use_external_data_format=True,
            calibrate_method=getattr(CalibrationMethod, calibration),
            extra_options={"MatMulConstBOnly": True},
        )

    return run


def calibration_feeds(policy: Policy, observations) -> tuple[list[dict], list[dict]]:
    """Prefix feeds of the observations and the expert graphs' feeds the fp32 prefix makes of them."""
    prefix_feeds, expert_feeds = [], []
    for o in observations:
        feed = policy.prefix_inputs(o.images, o.prompt, o.state)
        k, v, mask, _, _ = policy.prefix.run(None, feed)
        action_prefix, delay = policy.rtc_inputs(None, o.state)  # nothing committed (graphs before RTC take neither)
        prefix_feeds.append(feed)
        expert_feeds.append(
            {
                "noise": policy.noise(o.seed),
                "prefix_k": k,
                "prefix_v": v,
                "prefix_mask": mask,
                "action_prefix": action_prefix,
                "delay": delay,
            }
        )
    return prefix_feeds, expert_feeds


@contextlib.contextmanager
def _patched(**attrs):
    saved = {name: getattr(quantize, name) for name in attrs}
    for name, value in attrs.items():
        setattr(quantize, name, value)
    try:
        yield
    finally:
        for name, value in saved.items():
            setattr(quantize, name, value)


def make_variant(bundle: Path, name: str, out: Path, manifest, calibration=None) -> Path:
    """Write variant ``name`` of the fp32 bundle to ``out`` with the gate off (its figures are the study's to take).
    ``calibration()``: the (prefix, expert) feeds static variants calibrate on."""
    method, kind, where = VARIANTS[name]
    if kind in ("MinMax", "Percentile"):
        if calibration is None:
            raise ValueError(f"{name} is calibrated on recorded frames: give the feeds it calibrates on")
        patches = {"_dynamic": _static(kind, *calibration()), "add_merged_experts": lambda root, m: m}
    elif method == "int8-tokens":
        patches = {"PER_TOKEN_GRAPHS": kind}
    elif method == "int8":
        patches = {"_dynamic": functools.partial(DYNAMIC, reduce_range=kind == "7-bit")}
    else:  # weight-only: the exporter's accuracy levels, or MatMulNBits' int8 compute (level 4) in every graph
        patches = {"ACCURACY_LEVEL": INT8_COMPUTE} if kind == "int8 compute" else {}
    vit_matmuls = 1 + 4 * manifest.config.vit_depth  # patch embedding, then per layer: qkv, out, fc1, fc2
    with _patched(keep_fp32=_keep(where, vit_matmuls), **patches):
        quantize.quantize_bundle(bundle, out, method=method, fidelity_samples=1, max_err_pct_range=float("inf"), min_router_agreement=0.0)
    return out


def study_precision(bundle: Path, data: Path, samples: int = 64, variants=DEFAULT_VARIANTS, progress=lambda msg: None) -> dict:
    """Margins of the fp32 router on both sets, then each variant's figures on both."""
    fp32 = Policy.load(bundle)
    manifest = fp32.manifest
    synthetic = [observation(i, manifest.camera_names, fp32.state_stats, base_seed=1) for i in range(samples)]
    frames = dataset_observations(data, manifest, samples, seed=0)
    sets = {"synthetic": synthetic, "frames": frames}
    report = {
        "bundle": str(bundle),
        "data": str(data),
        "samples": samples,
        "margins": {
            name: dict(zip(("min", "p5", "p50"), np.percentile(router_margins(fp32, s), [0, 5, 50]).tolist())) for name, s in sets.items()
        },
        "variants": {},
    }
    calibration = functools.cache(
        lambda: calibration_feeds(fp32, dataset_observations(data, manifest, min(samples, 32), seed=CALIBRATION_SEED))
    )
    for name in variants:
        progress(f"{name}: quantizing")
        with tempfile.TemporaryDirectory() as tmp:
            variant = Policy.load(make_variant(bundle, name, Path(tmp) / name, manifest, calibration))
            progress(f"{name}: comparing")
            report["variants"][name] = {
                set_name: fidelity.run_and_compare(variant, fp32, samples, s.__getitem__, fp32.action_stats) for set_name, s in sets.items()
            }
            del variant
    return report


def table(report: dict) -> Table:
    t = Table(title=f"int8 variants of {report['bundle']} vs fp32, {report['samples']} observations per set")
    for column in (
        "variant",
        "synthetic: error % of range",
        "router agreement",
        f"frames of {Path(report['data']).name}: error",
        "router agreement",
    ):
        t.add_column(column, justify="left" if column == "variant" else "right")
    for name, sets in report["variants"].items():
        s, f = sets["synthetic"], sets["frames"]
        t.add_row(
            name,
            f"{s['max_abs_err_pct_range']:.2f}",
            f"{s['router_agreement']:.1%}",
            f"{f['max_abs_err_pct_range']:.2f}",
            f"{f['router_agreement']:.1%}",
        )
    margins = ", ".join(f"{k} min {v['min']:.3f} p5 {v['p5']:.3f} p50 {v['p50']:.3f}" for k, v in report["margins"].items())
    t.caption = f"fp32 router top-two margin: {margins}"
    return t


def variant_names(parser: argparse.ArgumentParser, text: str, allowed) -> list[str]:
    """--variants a,b,... -> the names, or the parser's usage error naming those not in ``allowed``."""
    names = [v.strip() for v in text.split(",") if v.strip()]
    if unknown := [v for v in names if v not in allowed]:
        parser.error(f"unknown variant(s) {', '.join(unknown)}; choose among {', '.join(allowed)}")
    return names


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m studies precision", description=__doc__.splitlines()[0])
    parser.add_argument("bundle", type=Path)
    parser.add_argument("--data", type=Path, required=True, help="a held-out demonstration set (the frames compared on)")
    parser.add_argument("--samples", type=int, default=64)
    parser.add_argument("--variants", default=",".join(DEFAULT_VARIANTS), help=f"comma-separated, among {', '.join(VARIANTS)}")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args(argv)
    names = variant_names(parser, args.variants, VARIANTS)
    console = Console(stderr=True, width=200)
    with console.status("") as status:
        report = study_precision(args.bundle, args.data, args.samples, names, progress=status.update)
    console.print(table(report))
    if args.json:
        write_json(args.json, report)


if __name__ == "__main__":
    main()
