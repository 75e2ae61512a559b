"""How well a bundle continues committed actions, offline: the demonstrator's own next actions committed, the error of
the free ones after them, per delay, on held-out recorded frames.

    python -m studies rtc_offline BUNDLE [BUNDLE ...] --data HELDOUT [--frames 256] [--delays 0,5,10,20]
        [--window 10] [--json out.json]

For each frame (`dataset_frames`: spread over the episodes, the bundle's own prompts, a noise seed each) and each
delay d, the recorded chunk's first d actions are committed (`Policy.infer(..., committed=...)`, routed by the
bundle's own router) and the ``window`` free actions right after them are compared with what the demonstrator did
there: mean squared error in the model's normalized action space (where every joint weighs alike), rows past the
episode's end left out; beside it, the same stretch of the chunk sampled with nothing committed, since later actions
are harder to predict whatever is committed. Every bundle sees the same frames and noise, so rows compare models: a prefix-conditioned
one (training-time RTC) against a plain one whose graphs inpaint. d = 0 is the plain chunk's error. A closed-loop
figure it is not: the sim's delay study (`python -m studies delay_study`) is that.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

from kinrt_edge.bench.dataset_observations import dataset_frames
from kinrt_edge.core.errors import ConfigError
from kinrt_edge.core.fsio import write_json
from kinrt_edge.runtime.policy import Policy


def free_action_errors(policy: Policy, frames, delays, window: int) -> dict[int, dict]:
    """{d: {"mse", "uncommitted_mse", "first_mse", "frames"}}: the error of the ``window`` actions after the d committed
    ones, that of the same actions in the chunk sampled with nothing committed (how hard that stretch of the future is
    anyway), and that of the first free action alone, over the frames whose recorded chunk reaches that far."""
    transform, horizon = policy.manifest.transform(), policy.manifest.horizon
    if max(delays) + window > horizon:
        raise ConfigError(f"delay {max(delays)} + window {window} exceeds the horizon {horizon}; ask for less")
    if max(delays) > policy.max_delay:
        raise ConfigError(f"{policy.manifest.root} takes at most {policy.max_delay} committed actions, {max(delays)} asked")
    dim = transform.action_dim
    errors = {d: {"mse": [], "uncommitted_mse": [], "first_mse": []} for d in delays}
    for obs, frame in frames:
        want = transform.action_prefix(frame.action_chunk, obs.state, horizon)[:, :dim]
        infer = lambda committed, o=obs: policy.infer(o.images, o.prompt, o.state, seed=o.seed, committed=committed).normalized_actions
        plain = infer(None)[:, :dim]
        for d in delays:
            valid = ~frame.action_is_pad[d : d + window]
            if not valid.any():
                continue
            got = infer(frame.action_chunk[:d])[:, :dim] if d else plain
            diff = (got - want)[d : d + window][valid]
            errors[d]["mse"].append(float(np.mean(diff**2)))
            errors[d]["first_mse"].append(float(np.mean(diff[0] ** 2)))
            errors[d]["uncommitted_mse"].append(float(np.mean(((plain - want)[d : d + window][valid]) ** 2)))
    return {d: {**{k: float(np.mean(v)) for k, v in e.items()}, "frames": len(e["mse"])} for d, e in errors.items()}


def study(bundles: list[Path], data: Path, frames: int = 256, delays=(0, 5, 10, 20), window: int = 10, progress=lambda m: None) -> dict:
    report = {"data": str(data), "frames": frames, "delays": list(delays), "window": window, "bundles": {}}
    for bundle in bundles:
        policy = Policy.load(bundle, threads=1)
        progress(f"{bundle}: {frames} frames x {len(delays)} delays")
        sample = dataset_frames(data, policy.manifest, frames, seed=0)
        report["bundles"][str(bundle)] = {
            "rtc": policy.manifest.rtc,
            "delays": {str(d): v for d, v in free_action_errors(policy, sample, delays, window).items()},
        }
    return report


def table(report: dict) -> Table:
    t = Table(
        title=f"MSE of the {report['window']} free actions after d committed ones (in brackets: the same actions with "
        f"nothing committed), {report['frames']} frames of {report['data']}"
    )
    t.add_column("bundle")
    t.add_column("rtc")
    for d in report["delays"]:
        t.add_column(f"d = {d}", justify="right")
    for name, row in report["bundles"].items():
        cells = [f"{row['delays'][str(d)]['mse']:.4f} ({row['delays'][str(d)]['uncommitted_mse']:.4f})" for d in report["delays"]]
        t.add_row(name, (row["rtc"] or {}).get("method", "-"), *cells)
    return t


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m studies rtc_offline", description=__doc__.splitlines()[0])
    parser.add_argument("bundles", type=Path, nargs="+")
    parser.add_argument("--data", type=Path, required=True, help="a held-out demonstration set")
    parser.add_argument("--frames", type=int, default=256)
    parser.add_argument("--delays", default="0,5,10,20")
    parser.add_argument("--window", type=int, default=10, help="free actions compared after the committed ones")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args(argv)
    delays = sorted({int(d) for d in args.delays.split(",") if d.strip()})
    console = Console(stderr=True, width=200)
    try:
        with console.status("") as status:
            report = study(args.bundles, args.data, args.frames, delays, args.window, progress=status.update)
    except ConfigError as err:
        parser.error(str(err))
    console.print(table(report))
    if args.json:
        write_json(args.json, report)


if __name__ == "__main__":
    main()
