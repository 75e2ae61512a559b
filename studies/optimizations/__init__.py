"""The optimizations tried for `kinrt-edge bench`, each measured against its alternative in one process run.

    python -m studies optimizations BUNDLE [--checkpoint CKPT] [--threads 2] [--rounds 10] [--only NAME,...] [--json out.json]

Every study times its variants interleaved (A, B, A, B, ...) on the same inputs and reports p50s
and their quotient; memory studies run each variant in its own subprocess. The studies, by file:

  threads.py
    spinning       intra-op pool threads spinning vs blocking when idle (the runtime's default: blocking)
    threads        1 vs N intra-op threads for the prefix and the expert graph
  session.py
    opt_level      ONNX Runtime graph optimization levels: session creation time and run time
    saved_model    loading the ORT-optimized graph saved to disk vs optimizing at every load
    io_binding     IO binding: prefix K/V kept as OrtValues and bound once, output preallocated
  graph_forms.py
    ffn            the folded wide FFN (one GeGLU of width 2h) vs separate shared + expert FFNs
    unrolled       T Euler steps unrolled in one graph vs one session call per step (needs --checkpoint; step_graph.py)
  sharing.py
    sharing        expert sessions sharing the bundle's common weights (add_initializer) vs not: RSS and speed
  merged_experts_study.py (opt-in: only with --only merged_experts; 12 RSS subprocesses, ~12 min at paper widths)
    merged_experts one session for all experts: the expert graphs merged under If(expert == k): RSS, speed, parity
  profile.py
    profile        ORT's per-op profile of the prefix and expert graphs: where the time goes (not a comparison)
  fusions_study.py (opt-in: not in a full run, only with --only fusions; ~20 rewritten graphs per graph)
    fusions        ORT's transformer optimizer and our RMSNorm/rotary/attention fusions: op counts, parity, speed

timing.py holds what they share: interleaved timing, the Inputs (one observation's feeds), open_session.
Each study's docstring lists the keys it returns. A timed comparison returns `ms` (name -> stats.summary of its
milliseconds) and `ratio_vs_<first variant>` (name -> its p50 / the first variant's p50).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from pathlib import Path

from kinrt_edge.bench.runner import machine_info
from kinrt_edge.core.errors import ConfigError
from studies.optimizations.fusions_study import study_fusions
from studies.optimizations.graph_forms import study_ffn, study_unrolled
from studies.optimizations.merged_experts_study import study_merged_experts
from studies.optimizations.profile import study_profile
from studies.optimizations.session import study_io_binding, study_opt_level, study_saved_model
from studies.optimizations.sharing import study_sharing
from studies.optimizations.threads import study_spinning, study_threads
from studies.optimizations.timing import Inputs

# name -> study, in the order a full run takes them. Every study is called with the keyword arguments
# bundle, threads, rounds, inputs, checkpoint and takes the ones it needs.
STUDIES: dict[str, Callable[..., dict]] = {
    "spinning": study_spinning,
    "threads": study_threads,
    "opt_level": study_opt_level,
    "saved_model": study_saved_model,
    "ffn": study_ffn,
    "unrolled": study_unrolled,
    "io_binding": study_io_binding,
    "sharing": study_sharing,
    "profile": study_profile,
}
# run only when named (--only): not part of a full run
OPT_IN: dict[str, Callable[..., dict]] = {"fusions": study_fusions, "merged_experts": study_merged_experts}


def check_names(names: Iterable[str]) -> list[str]:
    """The study names, in the order given and without repeats; a ConfigError names any unknown one."""
    chosen = list(dict.fromkeys(names))
    unknown = [n for n in chosen if n not in STUDIES and n not in OPT_IN]
    if unknown:
        raise ConfigError(f"unknown studies {unknown}; choose from {', '.join([*STUDIES, *OPT_IN])}")
    if not chosen:
        raise ConfigError(f"no study chosen; choose from {', '.join([*STUDIES, *OPT_IN])}")
    return chosen


def run_studies(
    bundle: Path,
    names: Iterable[str] | None = None,
    threads: int = 2,
    rounds: int = 10,
    checkpoint: Path | None = None,
    on_start: Callable[[str], None] | None = None,
    on_result: Callable[[str, dict], None] | None = None,
) -> dict:
    """Run the named studies (all by default) on `bundle`; the report: bundle, threads, rounds, machine, studies {name: result}.

    on_start / on_result are called before and after each study (the CLI prints progress with them: a paper-sized run takes long).
    """
    chosen = check_names(STUDIES if names is None else names)
    if rounds < 1:
        raise ConfigError(f"rounds={rounds}: a study needs at least one timed round")
    bundle = Path(bundle)
    inputs = Inputs(bundle, threads)
    report = {"bundle": str(bundle), "threads": threads, "rounds": rounds, "machine": machine_info(), "studies": {}}
    for name in chosen:
        if on_start:
            on_start(name)
        result = (STUDIES | OPT_IN)[name](bundle=bundle, threads=threads, rounds=rounds, inputs=inputs, checkpoint=checkpoint)
        report["studies"][name] = result
        if on_result:
            on_result(name, result)
    return report


__all__ = ["OPT_IN", "STUDIES", "Inputs", "check_names", "run_studies"]
