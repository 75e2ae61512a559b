"""One session for all experts: the bundle's expert graphs merged into one graph with an ``expert`` input.

The expert graphs differ only in each expert's own FFN weights (``expert_k.data``); everything else (attention,
norms, the shared FFN half, the time constants) is the same tensor in ``experts_shared.data``. A merged graph
holds the common tensors once and each expert's own tensors under ``expert<k>/<name>``, and picks the expert with
ONNX ``If`` nodes. The chain is flat, r_k = If(expert == k, branch k, r_{k-1}), so that every branch is one graph
deep: nested, If(expert == 0, b0, If(expert == 1, b1, ...)), ORT 1.32 prepacks only the first branch's weights (the
weights of deeper branches stay unpacked and those experts run ~1.5x slower at paper widths; form site-nested
keeps that measurement). Forms (MERGED_FORMS):

  select  the chain returns expert k's raw weights; the graph is the bundle's otherwise. The FFN's
          Concat(shared, expert) then runs per call and its MatMuls have a non-constant B: nothing to prepack.
  loop    one chain around the whole denoising loop, each branch the full T-step body of expert k (the form export
          writes: export/merged_experts.py, whose helpers the other forms share). Every
          weight-only subexpression (the attention Transposes once, each expert's FFN Concat once per expert) is
          hoisted to the main graph so ORT folds it once; the branches read the folded tensors from the outer scope.
  site    one chain per FFN call (per layer and step); attention stays in the main graph (prepacked once),
          each branch is one expert's folded FFN reading that expert's hoisted Concat.
  split   site, with the folded GeGLU split by hidden unit (exact: each unit is gelu(x wg) * (x wu) times its row
          of down): the shared half runs in the main graph on the shared tensors as stored, each branch runs
          expert k's half; no Concat, so nothing shared is copied per expert.
  site-nested  site with the nested chain.

The forms rewrite the expert graphs as traced: run the study on a `kinrt-edge export --no-fuse` bundle (the fused
graphs' folded constants break the split form's Concat lookup; not ported).

Peak RSS needs a fresh process per variant: `study_merged_experts` runs
`python -m studies.optimizations.merged_experts_study BUNDLE --graphs DIR --variant V`, which prints `rss_probe`'s result.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
from onnx import helper

from export.merged_experts import PARITY_TOLERANCE as PARITY_TOLERANCE
from export.merged_experts import (
    build_merged_graph,
    constant_nodes,
    expert_tests,
    flat_chain,
    merged_model,
    own_names,
    own_of,
    renamed,
    value_info,
)
from kinrt_edge.bench.observations import observation
from kinrt_edge.bench.probe import peak_rss_mb
from kinrt_edge.core.graph_io import EXPERT_INDEX_INPUT, PREFIX_OUTPUTS, expert_feed
from kinrt_edge.runtime.bundle import load_bundle
from kinrt_edge.runtime.policy import session_options
from studies.optimizations.timing import Inputs, interleaved, open_session

MERGED_FORMS = ("select", "loop", "site", "split", "site-nested")
EXPERT_INPUT = EXPERT_INDEX_INPUT
NO_PREPACK = "+no-prepack"
BASELINES = ("default one", "default all")  # the runtime's way: prefix + one / all per-expert sessions
REPO = Path(__file__).resolve().parents[2]


def variants() -> tuple[str, ...]:
    """Every RSS probe: the two baselines, then each merged form with and without prepacking."""
    return (*BASELINES, *(f"{form}{suffix}" for form in MERGED_FORMS for suffix in ("", NO_PREPACK)))


# ----------------------------------------------------------------------------------------------- building


def _nested_chain(branches: list[tuple[list, list[str]]], outputs: list[str], types: dict, tag: str) -> list:
    """If(expert == 0, branch 0, If(expert == 1, branch 1, ... branch N-1)); ``branches``: (nodes, output names).
    Branch k > 0 lies k + 1 graphs deep (measured: ORT then leaves its weights unprepacked; see the module doc)."""

    def graph(nodes, outs, name):
        return helper.make_graph(nodes, name, [], [value_info(o, types.get(r)) for o, r in zip(outs, outputs)])

    nodes, outs = branches[-1]
    otherwise = graph(nodes, outs, f"{tag}_e{len(branches) - 1}")
    for k in range(len(branches) - 2, -1, -1):
        nodes, outs = branches[k]
        names = outputs if k == 0 else [f"{tag}/else{k}/{o}" for o in outputs]
        node = helper.make_node(
            "If", [f"{EXPERT_INPUT}_is_{k}"], names, then_branch=graph(nodes, outs, f"{tag}_e{k}"), else_branch=otherwise
        )
        if k == 0:
            return [node]
        otherwise = helper.make_graph([node], f"{tag}_else{k}", [], [value_info(o, types.get(r)) for o, r in zip(names, outputs)])
    raise ValueError("a chain needs two experts or more")


def _ffn_sites(body: list, dependent: set[str]) -> list[tuple[list, str, str]]:
    """Each FFN call in the body: (its nodes, in order; its output; its input x). An FFN call ends in the MatMul by the down
    weights (B depends on an expert's weights, A on no such MatMul's input) and starts at x, the A of the gate and
    up MatMuls; its nodes are everything between, found walking back from the down MatMul."""
    producer = {o: n for n in body for o in n.output}
    routed = [n for n in body if n.op_type == "MatMul" and n.input[1] in dependent]
    uses = {}
    for n in routed:
        uses[n.input[0]] = uses.get(n.input[0], 0) + 1
    shared_a = {a for a, count in uses.items() if count > 1}  # x: the A of both the gate and the up MatMul
    sites = []
    for down in routed:
        if down.input[0] in shared_a:
            continue  # gate or up
        region, stack, x = {id(down): down}, [down], None
        while stack:
            node = stack.pop()
            if node.op_type == "MatMul" and node.input[1] in dependent and node is not down:
                x = node.input[0]
                continue  # gate/up MatMul: x is the site's input
            for i in node.input:
                p = producer.get(i)
                if p is not None and id(p) not in region and i not in shared_a:
                    region[id(p)] = p
                    stack.append(p)
        sites.append(([n for n in body if id(n) in region], down.output[0], x))
    return sites


def build_merged(bundle: Path, form: str, out: Path) -> Path:
    """Write the merged graph of `form` (and a copy of the data files it reads) into `out`; returns its path."""
    m = load_bundle(bundle, verify=False)
    models = [onnx.load(str(m.path(g.file)), load_external_data=False) for g in m.experts]
    for model in models:  # the data files, under their own names: ORT reads external data from the graph's folder
        for t in model.graph.initializer:
            for entry in t.external_data:
                if entry.key == "location" and not (out / entry.value).exists():
                    shutil.copyfile(m.root / entry.value, out / entry.value)
    path = out / f"experts_{form}.onnx"
    if form == "loop":  # the form the exporter writes (export/merged_experts.py)
        onnx.save(build_merged_graph(models), str(path))
        return path
    base, own = models[0].graph, own_names(models)
    count = len(models)
    const_nodes, _, dependent = constant_nodes(base, own)
    const_ids = {id(n) for n in const_nodes}
    body = [n for n in base.node if id(n) not in const_ids]
    types = {v.name: v for v in (*base.value_info, *base.output)}
    tests = expert_tests(count)
    # for expert k: its own weights and everything computed from them get its names; the rest is shared
    in_expert = lambda k: lambda name: own_of(k, name) if name in dependent else name  # noqa: E731

    if form == "select":
        ordered = sorted(own)
        branches = [
            ([helper.make_node("Identity", [own_of(k, n)], [f"sel{k}/{n}"]) for n in ordered], [f"sel{k}/{n}" for n in ordered])
            for k in range(1, count)
        ]
        init_types = {t.name: helper.make_tensor_value_info(t.name, t.data_type, list(t.dims)) for t in base.initializer}
        chain = flat_chain(branches, ordered, init_types, "select", [own_of(0, n) for n in ordered], first=1)
        nodes = [*tests, *chain, *base.node]
    elif form in ("site", "split", "site-nested"):
        split = form == "split"
        hoisted = [n for n in const_nodes if not any(o in dependent for o in n.output)]
        # split: the folded weights Concat(shared half, expert half) -> the halves, read where they lie
        halves = {n.output[0]: list(n.input) for n in const_nodes if n.op_type == "Concat" and any(i in own for i in n.input)}
        if not split:
            for k in range(count):
                hoisted += [renamed(n, in_expert(k)) for n in const_nodes if any(o in dependent for o in n.output)]
        sites = _ffn_sites(body, dependent)
        if not sites:
            raise ValueError("no FFN call found in the expert graph")
        replace = {}  # id(last node of a site) -> what computes the site; the site's other nodes are dropped
        dropped = set()
        for s, (region, output, x) in enumerate(sites):
            local = {o for n in region for o in n.output}
            outside = {i for n in body if id(n) not in {id(r) for r in region} for i in n.input}
            if (local - {output}) & outside:
                raise ValueError(f"FFN call {s}: a value inside it is read outside it; cannot put it in a branch")
            branches = []
            for k in range(count):
                if split:  # expert k's half of the GeGLU: (gelu(x Wg_k) * x Wu_k) Wd_k, exact by hidden unit
                    name = lambda v, k=k, s=s, local=local: (  # noqa: E731
                        f"s{s}b{k}/{v}" if v in local else own_of(k, next(i for i in halves[v] if i in own)) if v in halves else v
                    )
                else:
                    name = lambda v, k=k, s=s, local=local: f"s{s}b{k}/{v}" if v in local else in_expert(k)(v)  # noqa: E731
                branches.append(([renamed(n, name) for n in region], [name(output)]))
            routed = f"{output}/expert" if split else output
            types[routed] = types.get(output)
            if form == "site-nested":
                site = _nested_chain(branches, [routed], types, f"site{s}")
            else:  # x: the shape of the FFN's output, a placeholder the chain never returns
                site = flat_chain(branches, [routed], types, f"site{s}", [x])
            if split:  # the shared half once, in the main graph, added to the chosen expert's half
                name = (
                    lambda v, s=s, local=local: f"s{s}sh/{v}"
                    if v in local
                    else next(i for i in halves[v] if i not in own)
                    if v in halves
                    else v
                )  # noqa: E731
                site = [*(renamed(n, name) for n in region), *site, helper.make_node("Add", [name(output), routed], [output])]
            replace[id(region[-1])] = site
            dropped |= {id(n) for n in region}
        ordered = [m for n in body for m in replace.get(id(n), [] if id(n) in dropped else [n])]
        nodes = [*hoisted, *tests, *ordered]
    else:
        raise ValueError(f"unknown form {form!r}; choose from {', '.join(MERGED_FORMS)}")

    onnx.save(merged_model(models, nodes, f"experts_{form}", own), str(path))
    return path


# ----------------------------------------------------------------------------------------------- measuring


def _merged_session(path: Path, threads: int, prepack: bool) -> ort.InferenceSession:
    opts = session_options(threads)
    if not prepack:
        opts.add_session_config_entry("session.disable_prepacking", "1")
    return ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])


def _feed_for(session: ort.InferenceSession, feed: dict) -> dict:
    """The feed names this graph takes (a bundle exported before real-time chunking has four inputs)."""
    names = {i.name for i in session.get_inputs()}
    return {k: v for k, v in feed.items() if k in names}


def rss_probe(bundle: Path, graphs: Path, variant: str, threads: int) -> dict:
    """One process: the prefix and the experts as `variant` says; each expert run twice (ORT allocates a session's
    planned memory on its second run; every branch of a merged graph gets its turn); peak RSS, and how long the
    expert sessions took to create."""
    m = load_bundle(bundle, verify=False)
    prefix = open_session(m.path(m.prefix.file), threads)
    o = observation(0, m.camera_names, m.state_stats)
    feed = m.transform().prefix_inputs(o.images, o.prompt, o.state)
    noise = np.random.default_rng(0).standard_normal((m.horizon, m.action_dim)).astype(np.float32)
    t = time.perf_counter()
    if variant in BASELINES:
        files = [m.path(g.file) for g in m.experts][: 1 if variant == "default one" else None]
        calls = [(open_session(f, threads), None) for f in files]
    else:
        form = variant.removesuffix(NO_PREPACK)
        merged = _merged_session(graphs / f"experts_{form}.onnx", threads, prepack=not variant.endswith(NO_PREPACK))
        calls = [(merged, k) for k in range(m.num_experts)]
    create_ms = (time.perf_counter() - t) * 1e3  # the expert sessions' creation: cold start
    times = []
    for session, k in calls:
        for _ in range(2):
            kv, v, mask, _, _ = prefix.run(list(PREFIX_OUTPUTS), feed)
            inputs = _feed_for(session, expert_feed(noise, kv, v, mask))
            if k is not None:
                inputs[EXPERT_INPUT] = np.asarray(k, np.int64)
            t = time.perf_counter()
            session.run(None, inputs)
            times.append((time.perf_counter() - t) * 1e3)
    return {"peak_rss_mb": peak_rss_mb(), "expert_run_ms": times, "session_create_ms": create_ms}


def _count_ifs(graph: onnx.GraphProto) -> int:
    """If nodes in the graph and its branches (a chain of N experts is N - 1 of them)."""
    return sum((n.op_type == "If") + sum(_count_ifs(a.g) for a in n.attribute if a.type == onnx.AttributeProto.GRAPH) for n in graph.node)


def _parity(graphs: dict[str, Path], inputs: Inputs, threads: int) -> dict:
    """({form: max abs difference over experts of the merged graph's actions against expert_k.onnx's},
    {form: the smallest max abs difference between expert 0's actions and another expert's, from the merged graph})."""
    m = inputs.policy.manifest
    singles = [open_session(m.path(g.file), threads) for g in m.experts]
    out, spread = {}, {}
    for form, path in graphs.items():
        merged = _merged_session(path, threads, prepack=True)
        worst, got = 0.0, []
        for k, single in enumerate(singles):
            feed = _feed_for(single, inputs.expert_feed)
            want = single.run(None, feed)[0]
            got.append(merged.run(None, {**feed, EXPERT_INPUT: np.asarray(k, np.int64)})[0])
            worst = max(worst, float(np.abs(got[-1] - want).max()))
        out[form] = worst
        spread[form] = min(float(np.abs(a - got[0]).max()) for a in got[1:])  # > 0: the index does pick an expert
    return out, spread


def _speed(graphs: dict[str, Path], inputs: Inputs, threads: int, rounds: int, experts: tuple[int, ...]) -> dict:
    """The per-expert graph vs each merged form (prepacking on and off) on experts `experts`, interleaved."""
    m = inputs.policy.manifest
    calls = {}
    for k in experts:
        single = open_session(m.path(m.experts[k].file), threads)
        calls[f"per-expert e{k}"] = lambda s=single, f=_feed_for(single, inputs.expert_feed): s.run(None, f)
    sessions = {f"{form}{sfx}": _merged_session(p, threads, prepack=not sfx) for form, p in graphs.items() for sfx in ("", NO_PREPACK)}
    for k in experts:
        for name, s in sessions.items():
            feed = {**_feed_for(s, inputs.expert_feed), EXPERT_INPUT: np.asarray(k, np.int64)}
            calls[f"{name} e{k}"] = lambda s=s, f=feed: s.run(None, f)
    timed = interleaved(calls, rounds)
    p50 = {name: summary["p50"] for name, summary in timed["ms"].items()}
    # the figure that decides: merged p50 / per-expert p50 of the same expert, averaged over the experts timed
    ratio = {name: float(np.mean([p50[f"{name} e{k}"] / p50[f"per-expert e{k}"] for k in experts])) for name in sessions}
    return {**timed, "ratio_vs_per_expert": ratio}


def study_merged_experts(bundle: Path, threads: int, rounds: int, inputs: Inputs, **_) -> dict:
    """The merged graph of each form: parity against the bundle's graphs, peak RSS against the runtime's per-expert
    sessions (one subprocess per variant), per-chunk expert-graph time against the per-expert graph.

    Returns forms, parity_max_abs_diff {form}, expert_spread {form} (see _parity), if_nodes {form}, rss {variant: {peak_rss_mb, expert_run_ms, session_create_ms}}, rss_over_default_one
    {variant}, graph_bytes {form: the .onnx file}, ms, ratio_vs_per-expert e0 (interleaved), ratio_vs_per_expert
    {form[+no-prepack]: merged p50 / per-expert p50, mean over experts 0 and 1}.
    """
    m = inputs.policy.manifest
    if m.num_experts < 2:
        return {"skipped": "a dense bundle has one expert graph: nothing to merge"}
    with tempfile.TemporaryDirectory() as tmp:
        graphs = {form: build_merged(bundle, form, Path(tmp)) for form in MERGED_FORMS}
        parity, spread = _parity(graphs, inputs, threads)
        rss = {}
        for variant in variants():
            cmd = [sys.executable, "-m", "studies.optimizations.merged_experts_study", str(bundle), "--graphs", tmp, "--variant", variant]
            done = subprocess.run([*cmd, "--threads", str(threads)], capture_output=True, text=True, check=True, cwd=REPO)
            rss[variant] = json.loads(done.stdout.strip().splitlines()[-1])
        speed = _speed(graphs, inputs, threads, rounds, experts=(0, 1))
        sizes = {form: p.stat().st_size for form, p in graphs.items()}
        ifs = {form: _count_ifs(onnx.load(str(p), load_external_data=False).graph) for form, p in graphs.items()}
    one = rss["default one"]["peak_rss_mb"]
    return {
        "forms": list(MERGED_FORMS),
        "parity_max_abs_diff": parity,
        "expert_spread": spread,
        "if_nodes": ifs,
        "rss": rss,
        "rss_over_default_one": {v: r["peak_rss_mb"] / one for v, r in rss.items()},
        "graph_bytes": sizes,
        **speed,
    }


def main(argv: list[str] | None = None) -> None:
    """The RSS probe's process (see the module doc)."""
    parser = argparse.ArgumentParser(prog="python -m studies.optimizations.merged_experts_study")
    parser.add_argument("bundle", type=Path)
    parser.add_argument("--graphs", type=Path, required=True)
    parser.add_argument("--variant", choices=variants(), required=True)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args(argv)
    print(json.dumps(rss_probe(args.bundle, args.graphs, args.variant, args.threads)))


if __name__ == "__main__":
    main()
