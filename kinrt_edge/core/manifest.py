"""`manifest.json`: the one contract between `export/` (the writer) and `kinrt_edge/` (the reader).

    bundle/
      manifest.json          this file: format version, model config, graph IO, norm stats, names, task prompts, sha256s
      prefix.onnx  + prefix.data            vision + prefix stream + router
      expert_<k>.onnx + expert_<k>.data     expert k's folded FFN weights (the part that differs)
      experts_shared.data                   weights every expert graph shares, stored once
      experts.onnx                          optional: all experts in one graph, picked by an `expert` input
                                            (reads the files above; export/merged_experts.py)
      paligemma_tokenizer.model             only with a SentencePiece tokenizer (openpi's prompts; paligemma_tokenizer.py)

`Manifest` is the typed form; `read_manifest` and `write_manifest` are its only reader and writer, and
`manifest_schema.SCHEMA` its JSON Schema. The graphs' input and output names, and the shapes a config implies
for them, are defined once in `graph_io.py`; the reader checks the recorded graphs against them.
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import hashlib
import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

from kinrt_edge.core.config import ADDED_FIELDS, KinRTConfig
from kinrt_edge.core.errors import BundleError, KinRTError
from kinrt_edge.core.fsio import atomic_write, sha256_file
from kinrt_edge.core.graph_io import DTYPES, GraphSpec, TensorSpec, expected_io, merged_expert_inputs
from kinrt_edge.core.paligemma_tokenizer import TYPE as PALIGEMMA_TYPE
from kinrt_edge.core.paligemma_tokenizer import PaliGemmaTokenizer
from kinrt_edge.core.tokenizer import TYPE as WORD_TYPE
from kinrt_edge.core.tokenizer import Tokenizer
from kinrt_edge.core.transforms import NormStats, ObservationTransform

MANIFEST_NAME = "manifest.json"
KIND = "kinrt-bundle"
FORMAT_VERSION = 2  # 2: config fields stored once (no top-level camera_names/action_mode), typed reader

QUANTIZATIONS = ("int8", "int8-weights", "int4", "int8-tokens")  # besides None (fp32): export/quantize.py says what each is
# The prefix graph's metadata key holding the digest of what the graphs were exported for (`contract_digest`).
CONTRACT_KEY = "kinrt.contract_sha256"


# Every key the writer writes; the reader refuses a manifest without one rather than guess a default.
REQUIRED = (
    "kind",
    "format_version",
    "created",
    "config",
    "steps",
    "joint_names",
    "delta_mask",
    "norm_stats",
    "tokenizer",
    "graphs",
    "weight_sharing",
    "quantization",
    "quantization_details",
    "parity",
    "fidelity",
    "checkpoint_extra",
    "files",
)
# Keys a manifest may lack: a bundle exported before the key existed. Absent reads as None, which says "unknown", not a
# guessed value, so the format version stays (and an older kinrt-edge still reads a newer bundle).
OPTIONAL = ("task_prompts", "rtc", "units", "start_pose")
RTC_METHODS = ("prefix_conditioning", "inpainting")  # trained with training-time RTC, or inpainted in the graph
# The units of state and actions (kinrt_edge/core/units.py converts at the robot's boundary): "rad", the robot's own
# (arm joints in radians, grippers in metres of finger travel; absent reads as it: every older bundle), or "deg" (the
# DIYRobot's recordings: arm joints in degrees, grippers as motor angle in degrees).
UNITS = ("rad", "deg")


@dataclass(frozen=True)
class FileEntry:
    sha256: str
    bytes: int


@dataclass(frozen=True)
class Manifest:
    config: KinRTConfig
    steps: int  # Euler steps unrolled into each expert graph
    joint_names: tuple[str, ...]
    delta_mask: tuple[bool, ...]  # True: that joint's actions are relative to the state
    state_stats: NormStats
    action_stats: NormStats
    tokenizer: Tokenizer | PaliGemmaTokenizer
    prefix: GraphSpec
    experts: tuple[GraphSpec, ...]
    parity: dict  # figures of the export's parity check against torch
    weight_sharing: dict = field(default_factory=dict)
    quantization: str | None = None  # None (fp32) or one of QUANTIZATIONS
    quantization_details: dict | None = None
    fidelity: dict | None = None  # a quantized variant's figures against the fp32 bundle
    checkpoint_extra: dict = field(default_factory=dict)
    # the prompt each sim task was trained with (task name -> prompt); None: unknown (an imported or random checkpoint)
    task_prompts: dict[str, str] | None = None
    # real-time chunking in the expert graphs: {"method": one of RTC_METHODS, "max_delay": committed actions at most};
    # None: a bundle exported before it (its graphs take no action prefix)
    rtc: dict | None = None
    # every expert in one graph (an `expert` input picks one) reading the same weights, so one session holds the
    # shared weights once; None: a bundle without it (older, or a dense model), run one session per expert graph
    merged_experts: GraphSpec | None = None
    # of state, actions and their norm stats: one of UNITS; None: a bundle exported before units were recorded (rad)
    units: str | None = None
    # the mean first state of the demonstrations (robot dim, in ``units``): where `run --robot` brings the arms before
    # an episode; None: unknown (an imported checkpoint), the URDF home pose is used (kinrt_edge/robot/approach.py)
    start_pose: tuple[float, ...] | None = None
    created: str = ""
    files: dict[str, FileEntry] = field(default_factory=dict)  # filled in by write_manifest
    root: Path | None = field(default=None, compare=False)  # the folder it was read from (not serialized)

    # -- what the runtime and the control loops read
    camera_names = property(lambda self: tuple(self.config.camera_names))
    horizon = property(lambda self: self.config.horizon)
    action_dim = property(lambda self: self.config.action_dim)  # the model's (openpi pads to 32)
    robot_dim = property(lambda self: len(self.joint_names))  # the robot's: state, stats and targets
    control_hz = property(lambda self: float(self.config.control_hz))
    image_size = property(lambda self: self.config.image_size)
    max_tokens = property(lambda self: self.config.max_tokens)
    num_experts = property(lambda self: len(self.experts))

    @property
    def prompt_state_tokens(self) -> int:
        """State values written into the prompt: one per robot joint when the model reads the state from its prompt."""
        return self.robot_dim if self.config.state_mode == "tokens" else 0

    @property
    def required_files(self) -> list[str]:
        """The files the runtime reads besides the manifest: the graphs, and a SentencePiece tokenizer's model."""
        tokenizer = [self.tokenizer.file] if isinstance(self.tokenizer, PaliGemmaTokenizer) else []
        merged = [] if self.merged_experts is None else [self.merged_experts.file]
        return [self.prefix.file, *(g.file for g in self.experts), *merged, *tokenizer]

    def path(self, name: str) -> Path:
        if self.root is None:
            raise BundleError("this manifest was not read from a bundle folder")
        return self.root / name

    @property
    def state_units(self) -> str:
        """The units the policy takes its state and gives its actions in: ``units``, or rad for an older bundle."""
        return self.units or "rad"

    def contract_digest(self) -> str:
        return contract_digest(
            self.config,
            self.steps,
            self.joint_names,
            self.delta_mask,
            self.state_stats,
            self.action_stats,
            self.tokenizer,
            self.rtc,
            self.state_units,
        )

    def transform(self) -> ObservationTransform:
        return ObservationTransform.for_model(self.config, self.tokenizer, self.state_stats, self.action_stats, self.delta_mask)

    # -- serialization
    def to_dict(self) -> dict:
        graph = lambda g: {
            "file": g.file,
            "inputs": [dataclasses.asdict(t) | {"shape": list(t.shape)} for t in g.inputs],
            "outputs": [dataclasses.asdict(t) | {"shape": list(t.shape)} for t in g.outputs],
        }
        return {
            "kind": KIND,
            "format_version": FORMAT_VERSION,
            "created": self.created,
            "config": self.config.to_dict(),
            "steps": self.steps,
            "joint_names": list(self.joint_names),
            "delta_mask": list(self.delta_mask),
            "norm_stats": {"state": self.state_stats.to_dict(), "actions": self.action_stats.to_dict()},
            "tokenizer": self.tokenizer.spec(),
            "graphs": {
                "prefix": graph(self.prefix),
                "experts": [graph(g) for g in self.experts],
                **({} if self.merged_experts is None else {"merged_experts": graph(self.merged_experts)}),
            },
            "weight_sharing": self.weight_sharing,
            "quantization": self.quantization,
            "quantization_details": self.quantization_details,
            "parity": self.parity,
            "fidelity": self.fidelity,
            "checkpoint_extra": self.checkpoint_extra,
            "task_prompts": self.task_prompts,
            # left out when absent: a bundle from before real-time chunking reads and writes as it was
            **({} if self.rtc is None else {"rtc": self.rtc}),
            **({} if self.units is None else {"units": self.units}),  # absent stays absent, as rtc
            **({} if self.start_pose is None else {"start_pose": list(self.start_pose)}),
            "files": {name: dataclasses.asdict(entry) for name, entry in sorted(self.files.items())},
        }

    @classmethod
    def from_dict(cls, data: dict, root: Path | None = None) -> Manifest:
        """Parse and check a manifest dict; any problem is one BundleError naming the field."""
        where = root / MANIFEST_NAME if root is not None else MANIFEST_NAME
        if not isinstance(data, dict) or data.get("kind") != KIND:
            raise BundleError(f"{where} is not a kinrt bundle manifest (kind != {KIND!r})")
        if data.get("format_version") != FORMAT_VERSION:
            raise BundleError(
                f"{where}: bundle format version {data.get('format_version')!r}, this kinrt-edge reads version "
                f"{FORMAT_VERSION}; re-export the checkpoint with this kinrt-edge"
            )
        missing = [k for k in REQUIRED if k not in data]
        if missing:
            raise BundleError(f"{where} lacks {', '.join(map(repr, missing))}; re-export the bundle")
        if isinstance(data["config"], dict):  # every config field is written: a default would silently change the model
            # (but for the fields added since, left out at their default so older files stay what they were)
            missing = [f.name for f in dataclasses.fields(KinRTConfig) if f.name not in data["config"] and f.name not in ADDED_FIELDS]
            if missing:
                raise BundleError(f"{where}: config lacks {', '.join(map(repr, missing))}; re-export the bundle")
        try:
            config = KinRTConfig.from_dict(data["config"])
            graphs = data["graphs"]
            manifest = cls(
                config=config,
                steps=int(data["steps"]),
                joint_names=tuple(str(n) for n in data["joint_names"]),
                delta_mask=tuple(bool(b) for b in data["delta_mask"]),
                state_stats=NormStats.from_dict(data["norm_stats"]["state"]),
                action_stats=NormStats.from_dict(data["norm_stats"]["actions"]),
                tokenizer=_tokenizer(data["tokenizer"], root),
                prefix=_graph(graphs["prefix"]),
                experts=tuple(_graph(g) for g in graphs["experts"]),
                parity=dict(data["parity"]),
                weight_sharing=dict(data["weight_sharing"]),
                quantization=data["quantization"],
                quantization_details=data["quantization_details"],
                fidelity=data["fidelity"],
                checkpoint_extra=dict(data["checkpoint_extra"]),
                task_prompts=_task_prompts(data.get("task_prompts")),
                rtc=None if data.get("rtc") is None else {"method": str(data["rtc"]["method"]), "max_delay": int(data["rtc"]["max_delay"])},
                merged_experts=None if graphs.get("merged_experts") is None else _graph(graphs["merged_experts"]),
                units=data.get("units"),
                start_pose=_start_pose(data.get("start_pose")),
                created=str(data["created"]),
                files={_bare(name): FileEntry(str(e["sha256"]), int(e["bytes"])) for name, e in data["files"].items()},
                root=root,
            )
        except KeyError as err:
            raise BundleError(f"{where} lacks {err.args[0]!r}; re-export the bundle") from None
        except BundleError:  # already says what is wrong with which file (a missing or altered tokenizer file)
            raise
        except (TypeError, ValueError, AttributeError, KinRTError) as err:
            raise BundleError(f"{where} is malformed ({err}); re-export the bundle") from None
        manifest._check()
        return manifest

    def _check(self) -> None:
        """Semantic checks the types cannot say: sane config values, the graphs' IO equal to what the config implies,
        names and statistics usable. One BundleError lists every problem, each naming its field."""
        where = self.root / MANIFEST_NAME if self.root is not None else MANIFEST_NAME
        cfg = self.config
        problems = [
            f"config.{name} {value!r} is outside [{lo:g}, {hi:g}]"
            for name, value, lo, hi in (
                ("horizon", cfg.horizon, 1, 1000),
                ("action_dim", cfg.action_dim, 1, 64),
                ("image_size", cfg.image_size, 8, 2048),
                ("max_tokens", cfg.max_tokens, 1, 8192),
                ("num_experts", cfg.num_experts, 0, 64),
                ("depth", cfg.depth, 1, 256),
                # the safety layer's per-step bounds scale with the period: a slow rate would loosen them
                ("control_hz", cfg.control_hz, 10, 1000),
            )
            if not lo <= value <= hi
        ]
        if not 1 <= self.steps <= 1000:
            problems.append(f"steps {self.steps} is outside [1, 1000]")
        # the robot's joints are the model's first action dimensions; the rest (openpi pads to 32) are padding
        if not 1 <= len(self.joint_names) <= cfg.action_dim or len(set(self.joint_names)) != len(self.joint_names):
            problems.append(f"joint_names {list(self.joint_names)} are not 1 to {cfg.action_dim} distinct names (config.action_dim)")
        if len(self.delta_mask) != len(self.joint_names):
            problems.append(f"delta_mask has {len(self.delta_mask)} flags for {len(self.joint_names)} joints")
        cameras = self.camera_names
        if not cameras or len(set(cameras)) != len(cameras) or not all(isinstance(c, str) and c for c in cameras):
            problems.append(f"config.camera_names {list(cameras)} are not distinct non-empty names")
        tok = self.tokenizer
        if isinstance(tok, PaliGemmaTokenizer):
            # the embedding table must hold every id the model file can produce (PaliGemma's table is its vocabulary)
            if tok.vocab_size > cfg.vocab_size:
                problems.append(f"tokenizer {tok.file} has {tok.vocab_size} pieces, more than config.vocab_size {cfg.vocab_size}")
            if tok.state_in_prompt != (cfg.state_mode == "tokens"):
                problems.append(
                    f"tokenizer format {tok.format!r} does not fit config.state_mode {cfg.state_mode!r} (pi05: tokens, pi0: linear)"
                )
        elif tok.vocab_size != cfg.vocab_size:
            problems.append(f"tokenizer vocabulary {tok.vocab_size} != config.vocab_size {cfg.vocab_size}")
        if self.units is not None and self.units not in UNITS:
            problems.append(f"units {self.units!r} is not one of {', '.join(UNITS)}")
        if self.start_pose is not None and len(self.start_pose) != self.robot_dim:
            problems.append(f"start_pose has {len(self.start_pose)} values, not one per joint ({self.robot_dim})")
        if self.quantization is not None and self.quantization not in QUANTIZATIONS:
            problems.append(f"unknown quantization {self.quantization!r}")
        # a listed prompt the model cannot take would fail on the first chunk of that task's episode
        for task, prompt in (self.task_prompts or {}).items():
            needs = self.tokenizer.length(prompt, self.prompt_state_tokens)
            if needs > cfg.max_tokens:
                problems.append(f"task_prompts[{task!r}] needs {needs} tokens, more than config.max_tokens {cfg.max_tokens}")
        for what, stats in (("state", self.state_stats), ("actions", self.action_stats)):
            problems += [f"norm_stats.{what}.{p}" for p in stats.problems(self.robot_dim)]
        if not problems:  # shapes follow from the config, so only a sane config is worth comparing against
            problems += self._io_problems()
        problems += self._rtc_problems()
        if problems:
            raise BundleError(f"{where}: {'; '.join(problems)}; re-export the bundle")

    def _rtc_problems(self) -> list[str]:
        if self.rtc is None:
            return []
        method, max_delay, cfg = self.rtc["method"], self.rtc["max_delay"], self.config
        if method not in RTC_METHODS:
            return [f"rtc.method {method!r} is not one of {', '.join(RTC_METHODS)}"]
        if not 0 <= max_delay < cfg.horizon:
            return [f"rtc.max_delay {max_delay} is not in 0..{cfg.horizon - 1} (config.horizon {cfg.horizon})"]
        trained = "prefix_conditioning" if cfg.rtc_max_delay else "inpainting"
        if method != trained or (cfg.rtc_max_delay and max_delay != cfg.rtc_max_delay):
            return [f"rtc {self.rtc} does not fit config.rtc_max_delay {cfg.rtc_max_delay} (the model was trained for {trained})"]
        return []

    def _io_problems(self) -> list[str]:
        want = expected_io(self.config, rtc=self.rtc is not None)
        routes = max(self.config.num_experts, 1)
        problems = [] if len(self.experts) == routes else [f"{len(self.experts)} expert graphs for {routes} experts (config.num_experts)"]
        graphs = [("prefix", self.prefix, self.prefix.file)] + [("expert", g, g.file) for g in self.experts]
        if self.merged_experts is not None:
            want["merged inputs"] = merged_expert_inputs(want["expert inputs"])
            want["merged outputs"] = want["expert outputs"]
            graphs.append(("merged", self.merged_experts, self.merged_experts.file))
            if len(self.experts) < 2:
                problems.append(f"graphs.merged_experts for {len(self.experts)} expert graph (a merged graph needs two or more)")
        for kind, graph, file in graphs:
            for side, got in (("inputs", graph.inputs), ("outputs", graph.outputs)):
                expected = want[f"{kind} {side}"]
                if got != expected:
                    show = lambda specs: [f"{t.name}{list(t.shape)}:{t.dtype}" for t in specs]
                    problems.append(f"graphs {file} {side} {show(got)}, the config implies {show(expected)}")
        return problems


def contract_digest(
    config: KinRTConfig,
    steps: int,
    joint_names,
    delta_mask,
    state_stats: NormStats,
    action_stats: NormStats,
    tokenizer: Tokenizer | PaliGemmaTokenizer,
    rtc: dict | None = None,
    units: str = "rad",
) -> str:
    """sha256 of what the graphs were exported for: config, steps, joint order, delta mask, norm stats, tokenizer
    (and the real-time chunking the expert graphs do, for bundles since: absent before, so their digests stay; and the
    units when not radians, so a rad bundle's digest is what it was and no edit turns its statistics into degrees).

    The export writes it into the prefix graph's metadata (under CONTRACT_KEY), and the graph files are hashed in the
    manifest, so a manifest edited after export (cameras swapped, a rate or a statistic changed) no longer matches
    its graphs, and the runtime refuses it instead of feeding cameras to the wrong slots."""
    body = {
        "config": config.to_dict(),
        "steps": int(steps),
        "joint_names": list(joint_names),
        "delta_mask": [bool(b) for b in delta_mask],
        "state_stats": state_stats.to_dict(),
        "action_stats": action_stats.to_dict(),
        "tokenizer": tokenizer.spec(),
    }
    if rtc is not None:
        body["rtc"] = dict(rtc)
    if units != "rad":
        body["units"] = str(units)
    return hashlib.sha256(json.dumps(body, sort_keys=True).encode()).hexdigest()


def _tokenizer(spec, root: Path | None) -> Tokenizer | PaliGemmaTokenizer:
    """The tokenizer a manifest names: SentencePiece (its model file in the bundle) or the word-level one (older bundles)."""
    if isinstance(spec, dict) and spec.get("type") == PALIGEMMA_TYPE:
        return PaliGemmaTokenizer.from_spec(spec, root)
    if isinstance(spec, dict) and spec.get("type") == WORD_TYPE:
        return Tokenizer.from_spec(spec)
    kind = spec.get("type") if isinstance(spec, dict) else spec
    raise BundleError(
        f"unknown tokenizer type {kind!r} in the manifest; this kinrt-edge reads {[WORD_TYPE, PALIGEMMA_TYPE]} (upgrade kinrt-edge or re-export the bundle)"
    )


def _bare(name: str) -> str:
    """A file named by the manifest must be a plain file name inside the bundle folder."""
    name = str(name)
    if not name or name in (".", "..") or "/" in name or "\\" in name or os.path.isabs(name):
        raise ValueError(f"file {name!r} is not a plain file name inside the bundle")
    return name


def _task_prompts(value) -> dict[str, str] | None:
    if value is None:
        return None
    if not isinstance(value, dict) or not all(isinstance(k, str) and k and isinstance(v, str) and v.strip() for k, v in value.items()):
        raise ValueError("task_prompts must be null or an object of task name -> non-empty prompt text")
    return dict(value)


def _start_pose(value) -> tuple[float, ...] | None:
    if value is None:
        return None
    ok = isinstance(value, list) and all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in value)
    if not ok:
        raise ValueError("start_pose must be null or a list of finite numbers, one per joint")
    return tuple(float(x) for x in value)


def _tensor(d: dict) -> TensorSpec:
    if d["dtype"] not in DTYPES:
        raise ValueError(f"tensor {d['name']!r} has dtype {d['dtype']!r}, not one of {DTYPES}")
    return TensorSpec(str(d["name"]), tuple(int(x) for x in d["shape"]), str(d["dtype"]))


def _graph(d: dict) -> GraphSpec:
    return GraphSpec(_bare(d["file"]), tuple(_tensor(t) for t in d["inputs"]), tuple(_tensor(t) for t in d["outputs"]))


def read_manifest(root: str | Path) -> Manifest:
    root = Path(root)
    path = root / MANIFEST_NAME
    if not path.is_file():
        raise BundleError(f"{root} is not a kinrt bundle: {MANIFEST_NAME} is missing (make one with `kinrt-edge export CKPT -o {root}`)")
    try:
        data = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise BundleError(f"{path} is not valid JSON ({err}); re-export the bundle") from None
    return Manifest.from_dict(data, root)


def write_manifest(root: str | Path, manifest: Manifest) -> Manifest:
    """Hash every other file in the folder into the manifest, stamp it and write it atomically; returns what was written."""
    root = Path(root)
    files = {p.name: FileEntry(sha256_file(p), p.stat().st_size) for p in sorted(root.iterdir()) if p.is_file() and p.name != MANIFEST_NAME}
    created = dt.datetime.now(dt.UTC).isoformat(timespec="seconds")
    written = dataclasses.replace(manifest, files=files, created=created, root=root)
    try:
        text = json.dumps(written.to_dict(), indent=2, allow_nan=False)  # NaN is not JSON: refuse rather than write it
    except ValueError:
        raise BundleError(
            f"{root}: the manifest would hold NaN or inf (norm stats or parity figures); check the checkpoint's weights and statistics"
        ) from None
    atomic_write(root / MANIFEST_NAME, text)
    return written
