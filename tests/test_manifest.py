"""manifest.json: every bundle the project writes follows the schema and reads back as written; the schema and the
runtime's reader refuse the same malformed manifests; write_manifest hashes everything and writes atomically."""

from __future__ import annotations

import copy
import dataclasses
import datetime as dt
import hashlib
import json
import re
import shutil

import jsonschema
import numpy as np
import pytest

from export.checkpoint import random_checkpoint
from export.exporter import export_bundle
from export.quantize import quantize_bundle
from kinrt_edge.core.errors import BundleError
from kinrt_edge.core.graph_io import prefix_input_names
from kinrt_edge.core.manifest import FORMAT_VERSION, MANIFEST_NAME, Manifest, read_manifest, write_manifest
from kinrt_edge.core.manifest_schema import SCHEMA, validate
from kinrt_edge.core.transforms import NormStats
from kinrt_edge.runtime.bundle import default_bundle_dir, load_bundle, resolve_bundle


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """A linear-state export (the prefix takes `state`), with the Manifest export_bundle returned."""
    out = tmp_path_factory.mktemp("linear") / "linear"
    ckpt = random_checkpoint("tiny", seed=1, state_mode="linear", router_type="linear")
    return out, export_bundle(ckpt, out, steps=1, parity_count=1)


@pytest.fixture(scope="module")
def quantized(tiny_bundle, tmp_path_factory):
    out = tmp_path_factory.mktemp("int8") / "int8"
    return out, quantize_bundle(tiny_bundle, out, method="int8-weights", fidelity_samples=4)


@pytest.fixture(params=["tiny", "linear", "int8", "shipped"])
def bundle(request):
    """(folder, the Manifest its writer returned or None) for every kind of bundle the project makes."""
    if request.param == "tiny":
        return request.getfixturevalue("tiny_bundle"), None
    if request.param == "linear":
        return request.getfixturevalue("exported")
    if request.param == "int8":
        return request.getfixturevalue("quantized")
    return resolve_bundle(None), None


def _json(root) -> dict:
    return json.loads((root / MANIFEST_NAME).read_text())


def test_every_bundle_validates_against_the_schema(bundle):
    root, _ = bundle
    data = _json(root)
    validate(data)
    m = load_bundle(root)  # verify=True: every file's size and sha256 as recorded
    assert m.to_dict()["format_version"] == FORMAT_VERSION
    assert [t.name for t in m.prefix.inputs] == list(prefix_input_names(m.config.state_mode))


def test_specific_bundles_say_what_they_are(exported, quantized):
    assert _json(exported[0])["config"]["state_mode"] == "linear"
    assert [t["name"] for t in _json(exported[0])["graphs"]["prefix"]["inputs"]][-1] == "state"
    q = _json(quantized[0])
    assert q["quantization"] == "int8-weights" and q["fidelity"]["samples"] == 4
    assert resolve_bundle(None) == default_bundle_dir()


def test_manifest_round_trips(bundle):
    root, returned = bundle
    data = _json(root)
    m = read_manifest(root)
    assert m.to_dict() == data  # the typed form loses nothing the file holds
    again = Manifest.from_dict(m.to_dict(), root)
    assert again.to_dict() == data
    if returned is not None:  # the writer returns what it wrote
        assert returned.to_dict() == data and returned.root == root


def test_manifests_compare_equal_after_a_round_trip(request):
    # One test over every kind of bundle: Manifest is a dataclass, so == compares its fields, norm stats included.
    for name in ("tiny_bundle", "exported", "quantized"):
        value = request.getfixturevalue(name)
        root = value if name == "tiny_bundle" else value[0]
        m = read_manifest(root)
        try:
            equal = Manifest.from_dict(m.to_dict(), root) == m
        except ValueError as err:
            pytest.fail(f"{name}: Manifest == Manifest raises instead of comparing ({err})")
        assert equal, name
    m = read_manifest(default_bundle_dir())
    assert Manifest.from_dict(m.to_dict(), m.root) == m


# ---------------------------------------------------------------------------------------------- rejections


def _problems(tmp_path, data: dict, pattern: str, schema: bool = True) -> list[str]:
    """Why `data` was not refused: by the schema (optionally), and by read_manifest and load_bundle with a BundleError
    matching `pattern`. Empty when all of them refused it."""
    problems = []
    if schema:
        try:
            validate(data)
            problems.append("the schema accepted it")
        except jsonschema.ValidationError:
            pass
    # A folder holding only the manifest: the reader must refuse it before it looks at any graph file,
    # and the pattern makes sure the refusal is for this problem, not for the missing files.
    folder = tmp_path / "tampered"
    folder.mkdir(exist_ok=True)
    (folder / MANIFEST_NAME).write_text(json.dumps(data))
    for reader in (read_manifest, load_bundle):
        try:
            reader(folder)
        except BundleError as err:
            if not re.search(pattern, str(err)):
                problems.append(f"{reader.__name__} refused it without saying {pattern!r}: {err}")
        else:
            problems.append(f"{reader.__name__} accepted it")
            break  # load_bundle would then only complain about the graph files this folder lacks
    return problems


def _check_rejected(tmp_path, data: dict, pattern: str, schema: bool = True) -> None:
    problems = _problems(tmp_path, data, pattern, schema)
    assert not problems, "; ".join(problems)


@pytest.fixture(scope="module")
def tiny_data(tiny_bundle) -> dict:
    return _json(tiny_bundle)


BAD_NAMES = ["/etc/passwd", "../prefix.onnx", "sub/prefix.onnx", "..", "..\\prefix.onnx"]


@pytest.mark.parametrize("name", BAD_NAMES)
@pytest.mark.parametrize("where", ["prefix", "expert", "files"])
def test_file_names_outside_the_bundle_are_refused(tmp_path, tiny_data, where, name):
    data = copy.deepcopy(tiny_data)
    if where == "prefix":
        data["graphs"]["prefix"]["file"] = name
    elif where == "expert":
        data["graphs"]["experts"][1]["file"] = name
    else:
        data["files"][name] = data["files"].pop("expert_1.data")
    _check_rejected(tmp_path, data, "not a plain file name")


MISSING = {
    "top-level": [(k,) for k in SCHEMA["required"]],
    "config": [("config", k) for k in SCHEMA["properties"]["config"]["required"]],
    "nested": [
        ("norm_stats", "actions"),
        ("norm_stats", "state", "q99"),
        ("graphs", "prefix"),
        ("graphs", "experts"),
        ("graphs", "prefix", "inputs"),
        ("files", "prefix.onnx", "sha256"),
    ],
}


@pytest.mark.parametrize("group", MISSING)
def test_a_missing_key_is_refused_and_named(tmp_path, tiny_data, group):
    not_refused = {}
    for path in MISSING[group]:
        data = copy.deepcopy(tiny_data)
        parent = data
        for key in path[:-1]:
            parent = parent[key]
        del parent[path[-1]]
        # The reader names the key (format_version as "format version").
        problems = _problems(tmp_path, data, path[-1].replace("_", "[_ ]"))
        if problems:
            not_refused["/".join(path)] = problems
    assert not not_refused, f"manifests missing these keys were not refused: {not_refused}"


def test_format_version_1_is_refused_with_re_export(tmp_path, tiny_data):
    data = dict(tiny_data, format_version=1)
    _check_rejected(tmp_path, data, "version 1.*re-export")


def _io(data, graph="prefix", kind="inputs") -> list:
    g = data["graphs"][graph] if graph == "prefix" else data["graphs"]["experts"][0]
    return g[kind]


IO_CASES = {
    "renamed-input": ("tiny", lambda d: _io(d)[2].update(name="token_ids")),
    "reordered-inputs": ("tiny", lambda d: _io(d).reverse()),
    "dropped-image-masks": ("tiny", lambda d: _io(d).pop(1)),
    "state-in-a-tokens-bundle": ("tiny", lambda d: _io(d).append({"name": "state", "shape": [14], "dtype": "float"})),
    "no-state-in-a-linear-bundle": ("linear", lambda d: _io(d).pop()),
    "renamed-prefix-output": ("tiny", lambda d: _io(d, kind="outputs")[4].update(name="expert_index")),
    "renamed-expert-input": ("tiny", lambda d: _io(d, graph="expert")[0].update(name="eps")),
}


@pytest.mark.parametrize("case", IO_CASES)
def test_graph_io_names_must_follow_the_contract(tmp_path, request, case):
    which, tamper = IO_CASES[case]
    root = request.getfixturevalue("tiny_bundle") if which == "tiny" else request.getfixturevalue("exported")[0]
    data = _json(root)
    tamper(data)
    _check_rejected(tmp_path, data, "prefix|expert|inputs|outputs")


def test_norm_stats_of_the_wrong_length_are_refused(tmp_path, tiny_data):
    # One q99 value would broadcast over all 14 joints and normalize every joint with the first one's range.
    data = copy.deepcopy(tiny_data)
    data["norm_stats"]["state"]["q99"] = data["norm_stats"]["state"]["q99"][:1]
    _check_rejected(tmp_path, data, "q99|norm|stats", schema=False)  # the schema cannot tie lengths to action_dim


def test_nan_in_a_manifest_on_disk_is_refused(tmp_path, tiny_data):
    # Python's json reads the non-JSON literal NaN; the reader must not hand NaN stats to the policy.
    data = copy.deepcopy(tiny_data)
    data["norm_stats"]["actions"]["q01"][3] = float("nan")  # quantile mode divides by q99 - q01
    _check_rejected(tmp_path, data, "NaN|nan|finite", schema=False)  # NaN is not JSON: out of the schema's reach


# ---------------------------------------------------------------------------------------------- write_manifest


@pytest.fixture
def bundle_copy(tiny_bundle, tmp_path):
    copy_dir = tmp_path / "bundle"
    shutil.copytree(tiny_bundle, copy_dir)
    return copy_dir


def _leftovers(folder) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name.startswith(".") or p.name.endswith(".tmp"))


@pytest.mark.parametrize("field, bad", [("state_stats", float("nan")), ("action_stats", float("inf"))])
def test_write_manifest_refuses_non_finite_stats_and_keeps_the_old_file(bundle_copy, field, bad):
    before = (bundle_copy / MANIFEST_NAME).read_bytes()
    m = read_manifest(bundle_copy)
    stats = getattr(m, field)
    mean = stats.mean.copy()
    mean[0] = bad
    with pytest.raises(BundleError, match="NaN or inf"):
        write_manifest(bundle_copy, dataclasses.replace(m, **{field: NormStats(mean, stats.std, stats.q01, stats.q99)}))
    assert (bundle_copy / MANIFEST_NAME).read_bytes() == before
    assert _leftovers(bundle_copy) == []


def test_write_manifest_hashes_every_file_and_leaves_no_temp_files(bundle_copy):
    (bundle_copy / "notes.txt").write_text("an extra file is part of the bundle too\n")
    m = read_manifest(bundle_copy)
    written = write_manifest(bundle_copy, m)
    assert _leftovers(bundle_copy) == []
    on_disk = sorted(p.name for p in bundle_copy.iterdir() if p.name != MANIFEST_NAME)
    assert sorted(written.files) == on_disk and "notes.txt" in written.files
    for name, entry in written.files.items():
        content = (bundle_copy / name).read_bytes()
        assert entry.sha256 == hashlib.sha256(content).hexdigest() and entry.bytes == len(content), name
    assert read_manifest(bundle_copy).to_dict() == written.to_dict() == _json(bundle_copy)
    assert dt.datetime.fromisoformat(written.created).tzinfo is not None
    load_bundle(bundle_copy)  # and the result verifies
    # A changed file gets a new hash on the next write.
    (bundle_copy / "notes.txt").write_text("changed\n")
    assert write_manifest(bundle_copy, m).files["notes.txt"].sha256 != written.files["notes.txt"].sha256


def test_nan_check_covers_parity_figures_too(bundle_copy):
    m = read_manifest(bundle_copy)
    with pytest.raises(BundleError, match="NaN or inf"):
        write_manifest(bundle_copy, dataclasses.replace(m, parity={**m.parity, "end_to_end_max_abs_err": float(np.nan)}))
    assert _leftovers(bundle_copy) == []


# ---------------------------------------------------------------------------------------------- task prompts


def test_task_prompts_may_be_listed_null_or_absent_and_stay_out_of_the_contract(tmp_path, tiny_data):
    assert tiny_data["task_prompts"] is None  # a random checkpoint: unknown
    listed = dict(tiny_data, task_prompts={"pick_box": "pick up the box"})
    absent = {k: v for k, v in tiny_data.items() if k != "task_prompts"}  # a bundle exported before the key
    for data, want in ((tiny_data, None), (listed, {"pick_box": "pick up the box"}), (absent, None)):
        validate(data)
        m = Manifest.from_dict(data)
        assert m.task_prompts == want and m.to_dict()["task_prompts"] == want
        # the prompts are not what the graphs were exported for: the sealed digest ignores them
        assert m.contract_digest() == Manifest.from_dict(tiny_data).contract_digest()


@pytest.mark.parametrize(
    "prompts,pattern,schema",
    [
        ({"pick_box": ""}, "task_prompts", True),
        ({"pick_box": 3}, "task_prompts", True),
        (["pick up the box"], "task_prompts", True),
        ({"pick_box": "pick " * 80}, r"task_prompts\['pick_box'\] needs \d+ tokens", False),  # the schema cannot count tokens
    ],
)
def test_bad_task_prompts_are_refused(tmp_path, tiny_data, prompts, pattern, schema):
    _check_rejected(tmp_path, dict(tiny_data, task_prompts=prompts), pattern, schema)
