"""The studies: experiments that measure the product, kept apart from it (kinrt_edge/, export/ and firmware_bridge/
never import this tree). Installed with the rest (`pip install -e .`); the studies that import torch or onnx need the
`export` extra.

    python -m studies                 list the studies
    python -m studies NAME [args]     run one: each is a module with its own argparse main(argv)

STUDY_MODULES below names each one and its module.
"""

from __future__ import annotations

# name -> (module, one line). The module is imported only when its study runs: most need the export extra or MuJoCo.
STUDY_MODULES: dict[str, tuple[str, str]] = {
    "optimizations": (
        "studies.optimizations.__main__",
        "the ONNX Runtime options tried for `kinrt-edge bench`, each against its alternative",
    ),
    "precision": ("studies.optimizations.precision", "which int8 keeps a trained bundle's actions (fidelity)"),
    "precision_speed": ("studies.optimizations.precision_speed", "what each precision variant costs (speed)"),
    "integer_kernels": ("studies.optimizations.integer_products", "which of ORT's integer matrix products are exact and fast here"),
    "expert_loading": ("studies.expert_loading", "peak RSS and chunk time of the merged expert graph beside one session per expert"),
    "bundle_chunk": ("studies.bundle_chunk", "a bundle's chunk as the robot runs it: load time, per-stage ms, resident memory"),
    "rtc_graphs": ("studies.rtc_graphs", "what real-time chunking costs inside the expert graph"),
    "rtc_offline": ("studies.rtc_offline", "how well a bundle continues committed actions, offline, on recorded frames"),
    "delay_study": ("studies.delay_study", "sim success against inference delay, per way of switching chunks"),
    "paired_gate": ("studies.paired_gate", "the closed-loop gate of a quantized bundle against its fp32 reference"),
    "latency_bench": ("studies.latency_bench", "round trip of `kinrt-edge serve` on the loopback"),
    "bomb_bench": ("studies.bomb_bench", "what hostile requests cost the other clients of `kinrt-edge serve`"),
    "cycle_bench": ("studies.cycle_bench", "how long one bridge cycle takes on the virtual DIYRobot"),
}
