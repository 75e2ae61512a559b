"""The bench report as rich tables on the terminal."""

from __future__ import annotations

from rich.console import Console
from rich.table import Table

STAGE_ORDER = ("preprocess", "prefix", "route", "denoise", "denoise_per_step", "postprocess", "safety")


def print_report(report: dict, console: Console) -> None:
    m, s = report["machine"], report["settings"]
    console.print(
        f"[bold]{m['cpu']}[/], {m['logical_cpus']} logical CPUs, onnxruntime {m['onnxruntime']}, {m['date']}; "
        f"{s['threads']} threads, {s['iters']} rounds after {s['warmup']} warm-up, T={s['steps']}; "
        f"load average at start {m['load_average'][0]:.2f}"
    )
    if "integer_form" in m:  # reports written before the forms have none
        console.print(f"int8-tokens integer products here: {m['integer_form']['form']} ({m['integer_form']['reason']})")
    backends = report["backends"]
    stages = [st for st in STAGE_ORDER if any(st in b["stages"] for b in backends.values())]
    stages += sorted({st for b in backends.values() for st in b["stages"]} - set(stages))
    table = Table(title="latency, ms: p50 / p95 / p99")
    table.add_column("backend")
    table.add_column("end to end", justify="right")
    for st in stages:
        table.add_column(st, justify="right")
    for name, b in backends.items():
        cells = [_pct(b["e2e_ms"])] + [_pct(b["stages"][st]) if st in b["stages"] else "-" for st in stages]
        table.add_row(name, *cells)
    console.print(table)
    checked = {name: b for name, b in backends.items() if "safety" in b["stages"]}
    if checked:
        parts = ", ".join(f"{name} {b.get('safety_rejected', 0)}/{b['stages']['safety']['n']}" for name, b in checked.items())
        console.print(f"safety: SafetyLayer.check of each chunk, timed after the inference (not in the end to end); rejected {parts}")

    if "torch_policies" in report:
        print_torch_policies(report["torch_policies"], console)

    table = Table(title=f"machine limit: sgemm peak {report['sgemm_peak_gflops']:.0f} GFLOP/s; memory and cold start")
    for col in ("backend", "prefix GFLOP/s", "of peak", "denoise step GFLOP/s", "of peak", "cold start ms", "peak RSS MiB"):
        table.add_column(col, justify="right" if col != "backend" else "left")
    for name, b in backends.items():
        table.add_row(
            name,
            f"{b['prefix_gflops']:.1f}",
            f"{b['prefix_fraction_of_peak']:.0%}",
            f"{b['denoise_step_gflops']:.1f}",
            f"{b['denoise_step_fraction_of_peak']:.0%}",
            _opt(b.get("cold_start_ms"), "{:.0f}"),
            _opt(b.get("peak_rss_mb"), "{:.0f}"),
        )
    console.print(table)
    if "rss_mb" in report:
        r = report["rss_mb"]
        console.print(
            f"bundle RSS: one expert {r['one_expert']:.0f} MiB, all experts {r['all_experts']:.0f} MiB "
            f"(x{r['all_over_one']:.2f}; interpreter + libraries {r['baseline']:.0f} MiB)"
        )

    table = Table(title="ratios (a/b = how many times faster b is), p50")
    table.add_column("pair")
    keys = sorted({k for pair in report["ratios"].values() for k in pair})
    for k in keys:
        table.add_column(k.removesuffix("_p50"), justify="right")
    for pair, values in report["ratios"].items():
        table.add_row(pair, *(f"{values[k]:.2f}x" if k in values else "-" for k in keys))
    console.print(table)

    if report["fidelity"]:
        table = Table(title="fidelity")
        for col in ("backend", "reference", "samples", "max abs err (normalized)", "% of action range", "router agreement"):
            table.add_column(col, justify="right" if col not in ("backend", "reference") else "left")
        for name, f in report["fidelity"].items():
            table.add_row(
                name,
                f["reference"],
                str(f["samples"]),
                f"{f['max_abs_err']:.2e}",
                f"{f['max_abs_err_pct_range']:.3f} %",
                f"{f['router_agreement']:.1%}",
            )
        console.print(table)
    if "extrapolated" in report:
        x = report["extrapolated"]
        parts = ", ".join(f"{n} {v['e2e_ms'] / 1e3:.1f} s" for n, v in x["backends"].items())
        console.print(f"extrapolated to {x['depth']} layers (ViT {x['vit_depth']}), by FLOPs, NOT measured: {parts}")


def print_torch_policies(tp: dict, console: Console) -> None:
    """Every torch thread policy of the run, the fastest (the one the torch ratios use) marked."""
    table = Table(title="torch thread policies, each in its own process, same rounds (ms: p50 / p95 / p99); torch = the fastest")
    pairs = list(dict.fromkeys(pair for v in tp["variants"].values() for pair in v["ratios"]))  # torch/ort, torch/ort-int8, ...
    for col in ("policy", "OMP_WAIT_POLICY, threads", "end to end", "prefix", "denoise", *pairs):
        table.add_column(col, justify="right" if col.startswith(("end", "prefix", "denoise", "torch")) else "left")
    for name, v in tp["variants"].items():
        child = v["child"]  # as the worker process itself saw them
        as_run = f"{child['omp_wait_policy'] or 'unset'}, {child['torch_threads']}"
        table.add_row(
            f"[bold]{name} *[/]" if name == tp["best"] else name,
            as_run,
            _pct(v["e2e_ms"]),
            _pct(v["stages"]["prefix"]),
            _pct(v["stages"]["denoise"]),
            *(_ratio(v, pair) for pair in pairs),
        )
    console.print(table)
    console.print(f"* torch at its best: [bold]{tp['best']}[/] (lowest end-to-end p50); the torch rows and ratios above and below are its")


def _ratio(variant: dict, pair: str) -> str:
    return f"{variant['ratios'][pair]['e2e_p50']:.2f}x" if pair in variant["ratios"] else "-"


def _pct(p: dict) -> str:
    return f"{p['p50']:.2f} / {p['p95']:.2f} / {p['p99']:.2f}"


def _opt(value, fmt: str) -> str:
    return "-" if value is None else fmt.format(value)
