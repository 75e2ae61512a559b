"""One stored int8 form, the kernel form picked at load: the probe measures, the choice follows it, the rewrite is exact."""

from __future__ import annotations

import json
import platform
import subprocess
import sys
import textwrap

import numpy as np
import onnx
import onnxruntime as ort
import pytest
from onnx import TensorProto, helper, numpy_helper
from typer.testing import CliRunner

from export.quantize import quantize_bundle
from kinrt_edge.cli import app
from kinrt_edge.core.errors import ConfigError
from kinrt_edge.runtime import integer_kernels, kernel_forms
from kinrt_edge.runtime.policy import Policy, session_options


@pytest.fixture(scope="module")
def tokens_bundle(tiny_bundle, tmp_path_factory):
    """int8-tokens of the tiny bundle, gate off (its untrained router is not what is tested here)."""
    out = tmp_path_factory.mktemp("forms") / "tokens"
    quantize_bundle(tiny_bundle, out, method="int8-tokens", max_err_pct_range=float("inf"), min_router_agreement=0.0)
    return out


@pytest.fixture(scope="module")
def measured():
    """This machine's probe, run now (not from a cache)."""
    return integer_kernels.run_probe()


def _probe(signed_error: int, signed_ms: float, unsigned_ms: float = 1.0) -> dict:
    """An injected probe result: what a CPU of that kind measures."""
    return {
        "flags": [],
        "products": {
            integer_kernels.UNSIGNED_PRODUCT: {"max_abs_error": 0, "best_ms": unsigned_ms},
            integer_kernels.SIGNED_PRODUCT: {"max_abs_error": signed_error, "best_ms": signed_ms},
        },
    }


def _exact(form: str, probe: dict) -> bool:
    return probe["products"][kernel_forms.FORMS[form]]["max_abs_error"] == 0


def test_the_probe_measures_what_mlas_dispatches(measured):
    """u8 x u8 is exact everywhere; on x86-64, u8 x s8 is exact exactly where MLAS has a VNNI or AMX kernel for it
    (integer_kernels' docstring), so the flags and the measurement must agree."""
    products = measured["products"]
    assert products[integer_kernels.UNSIGNED_PRODUCT]["max_abs_error"] == 0
    assert all(p["best_ms"] > 0 for p in products.values())
    flags = set(measured["flags"])
    signed_error = products[integer_kernels.SIGNED_PRODUCT]["max_abs_error"]
    if platform.machine() in ("x86_64", "AMD64"):
        vnni = "amx_int8" in flags or "avx512_vnni" in flags or ("avx_vnni" in flags and "avx512bw" not in flags)
        assert (signed_error == 0) == vnni, (flags, signed_error)
    speedup = products[integer_kernels.UNSIGNED_PRODUCT]["best_ms"] / products[integer_kernels.SIGNED_PRODUCT]["best_ms"]
    signed = signed_error == 0 and speedup >= kernel_forms.SIGNED_MIN_SPEEDUP
    choice = kernel_forms.choose(measured)
    assert choice.form == (kernel_forms.SIGNED if signed else kernel_forms.UNSIGNED), choice
    assert f"u8 x s8 max error {signed_error} against int64" in choice.reason


def test_an_inexact_signed_product_gives_the_unsigned_form(monkeypatch):
    monkeypatch.delenv(kernel_forms.FORM_ENV, raising=False)
    inexact = kernel_forms.choose(_probe(signed_error=704079, signed_ms=0.5))  # faster, but saturated (AVX2)
    assert inexact.form == kernel_forms.UNSIGNED and "not exact" in inexact.reason
    assert kernel_forms.choose(_probe(signed_error=0, signed_ms=0.5)).form == kernel_forms.SIGNED  # VNNI: exact, 2x
    same_kernel = kernel_forms.choose(_probe(signed_error=0, signed_ms=0.98))  # ARM64 UDOT: one kernel for both
    assert same_kernel.form == kernel_forms.UNSIGNED and "not faster" in same_kernel.reason
    with pytest.raises(ConfigError, match="does not compute u8 x s8 exactly"):
        kernel_forms.choose(_probe(signed_error=1, signed_ms=0.5), forced=kernel_forms.SIGNED)
    monkeypatch.setenv(kernel_forms.FORM_ENV, "unsigned")
    assert kernel_forms.choose(_probe(signed_error=0, signed_ms=0.5)).reason.startswith("forced by KINRT_EDGE_INTEGER_FORM=unsigned")
    monkeypatch.setenv(kernel_forms.FORM_ENV, "int4")
    with pytest.raises(ConfigError, match="KINRT_EDGE_INTEGER_FORM='int4': choose one of unsigned, signed"):
        kernel_forms.choose(_probe(signed_error=0, signed_ms=0.5))
    assert kernel_forms.pick(None) is None and kernel_forms.pick("int8") is None  # fp32 and the other methods


def test_the_probe_cache_round_trips_and_a_corrupt_one_is_rewritten(tmp_path):
    path = tmp_path / "kinrt-edge" / "integer_kernels.json"
    first = integer_kernels.probe(path)
    assert first["cached"] is None
    payload = json.loads(path.read_text())
    assert payload["version"] == integer_kernels.CACHE_VERSION and list(payload["probes"]) == [integer_kernels.machine_key()]
    again = integer_kernels.probe(path)
    assert again["cached"] == str(path) and again["products"] == first["products"]
    for corrupt in (b"\x00{not json", b'{"version": 1, "probes": {"' + integer_kernels.machine_key().encode() + b'": {"products": 3}}}'):
        path.write_bytes(corrupt)
        fresh = integer_kernels.probe(path)
        assert fresh["cached"] is None  # measured again, not read
        assert integer_kernels.read_cache(path)[integer_kernels.machine_key()]["products"] == fresh["products"]
    other = {"version": 1, "probes": {"another computer": {**first, "cpu": "elsewhere"}}}
    path.write_text(json.dumps(other))  # a home folder shared between computers keeps each one's probe
    integer_kernels.probe(path)
    assert set(integer_kernels.read_cache(path)) == {"another computer", integer_kernels.machine_key()}


def _product_model(w_u8: np.ndarray, zero_points: np.ndarray, bias: bool, shared: bool) -> onnx.ModelProto:
    """x (float) -> per-row-free u8 quantization by the graph's input -> MatMulIntegerToFloat with u8 weights."""
    k, n = w_u8.shape
    inits = [
        numpy_helper.from_array(w_u8, "w"),
        numpy_helper.from_array(np.array(0.5, np.float32), "a_scale"),
        numpy_helper.from_array(np.linspace(0.1, 1, n).astype(np.float32), "w_scale"),
        numpy_helper.from_array(np.array(128, np.uint8), "a_zero"),
        numpy_helper.from_array(zero_points, "w_zero"),
        numpy_helper.from_array(np.arange(n, dtype=np.float32), "bias"),
    ]
    inputs = ["a", "w", "a_scale", "w_scale", "a_zero", "w_zero", *(["bias"] if bias else [])]
    nodes = [helper.make_node("MatMulIntegerToFloat", inputs, ["y"], domain="com.microsoft")]
    outputs = [helper.make_tensor_value_info("y", TensorProto.FLOAT, [8, n])]
    if shared:  # a second product of the same weight: converted once
        nodes.append(helper.make_node("MatMulIntegerToFloat", inputs[:6], ["y2"], domain="com.microsoft"))
        outputs.append(helper.make_tensor_value_info("y2", TensorProto.FLOAT, [8, n]))
    graph = helper.make_graph(nodes, "g", [helper.make_tensor_value_info("a", TensorProto.UINT8, [8, k])], outputs, inits)
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17), helper.make_opsetid("com.microsoft", 1)])


@pytest.mark.parametrize("bias, shared, per_column", [(False, False, False), (True, True, True)])
def test_the_rewrite_is_exact(bias, shared, per_column):
    """Bytes a CPU without VNNI multiplies exactly in both forms (|w - 128| <= 64: no int16 pair sum saturates), so
    the two graphs must agree bit for bit here too: the rewrite, not the kernel, is what is tested."""
    rng = np.random.default_rng(0)
    w_u8 = rng.integers(128 - 64, 128 + 65, (96, 40), dtype=np.uint8)
    zero_points = np.full(40, 128, np.uint8) if per_column else np.array(128, np.uint8)
    model = _product_model(w_u8, zero_points, bias, shared).SerializeToString()
    rewritten, changed = kernel_forms.signed_weights(model)
    assert changed == (2 if shared else 1)
    graph = onnx.load_from_string(rewritten).graph
    products = [n for n in graph.node if n.op_type == "MatMulIntegerToFloat"]
    assert all(len(p.input) == (7 if p.input[-1] == "bias" else 5) and p.input[1] == "w.s8" for p in products)
    assert [n.input[5] for n in products if len(n.input) == 7] == ([""] if bias else [])
    assert [n.op_type for n in graph.node].count("Cast") == 2  # one conversion, however many products read it
    a = rng.integers(1, 256, (8, 96), dtype=np.uint8)
    runs = [ort.InferenceSession(m, providers=["CPUExecutionProvider"]).run(None, {"a": a}) for m in (model, rewritten)]
    for unsigned, signed in zip(*runs):
        assert np.array_equal(unsigned, signed)
    # other zero points than 128 (not int8-tokens' form) are left as they are
    assert kernel_forms.signed_weights(_product_model(w_u8, np.array(100, np.uint8), bias, shared).SerializeToString())[1] == 0


def test_the_signed_form_folds_into_int8_weights(tokens_bundle, tmp_path):
    """On the bundle's prefix graph, ONNX Runtime folds every conversion into an int8 initializer before packing:
    the session holds no Cast of a weight and every product reads int8 weights."""
    prefix = (tokens_bundle / "prefix.onnx").read_bytes()
    stored = onnx.load_from_string(prefix)
    count = sum(n.op_type == "MatMulIntegerToFloat" for n in stored.graph.node)
    rewritten, changed = kernel_forms.signed_weights(prefix)
    assert count > 0 and changed == count
    opts = session_options(1)
    opts.optimized_model_filepath = str(tmp_path / "optimized.onnx")
    opts.add_session_config_entry("session.model_external_initializers_file_folder_path", str(tokens_bundle))
    ort.InferenceSession(rewritten, opts, providers=["CPUExecutionProvider"])
    optimized = onnx.load(str(tmp_path / "optimized.onnx"), load_external_data=False).graph
    types = {t.name: t.data_type for t in optimized.initializer}
    products = [n for n in optimized.node if n.op_type == "MatMulIntegerToFloat"]
    assert len(products) == count and all(types.get(n.input[1]) == TensorProto.INT8 for n in products)
    assert not any(n.op_type in ("Cast", "Sub") and n.input[0].endswith((".u8", ".s8.i32")) for n in optimized.node)
    assert kernel_forms.signed_weights((tokens_bundle / "expert_0.onnx").read_bytes())[1] == 0  # fp32 experts


def test_each_exact_form_gives_bit_identical_actions(tokens_bundle, measured):
    """Every form this CPU computes exactly, forced in turn, gives the same actions, bit for bit; a form it does not
    compute exactly (u8 x s8 on AVX2 without VNNI) is refused when forced and never picked."""
    exact = [form for form in kernel_forms.FORMS if _exact(form, measured)]
    assert kernel_forms.UNSIGNED in exact
    for form in set(kernel_forms.FORMS) - set(exact):
        with pytest.raises(ConfigError, match=f"does not compute {kernel_forms.FORMS[form]} exactly"):
            Policy.load(tokens_bundle, integer_form=form, integer_probe=measured)
        assert Policy.load(tokens_bundle, integer_probe=measured).integer_form.form != form
    policies = {form: Policy.load(tokens_bundle, integer_form=form, integer_probe=measured) for form in exact}
    assert {form: p.integer_form.form for form, p in policies.items()} == {form: form for form in exact}
    ref = policies[kernel_forms.UNSIGNED]
    rng = np.random.default_rng(7)
    for i in range(3):
        images = {name: rng.integers(0, 256, (60, 80, 3), dtype=np.uint8) for name in ref.manifest.camera_names}
        state = (ref.state_stats.mean + 0.1 * i).astype(np.float32)
        outs = {form: p.infer(images, "pick box", state, seed=i) for form, p in policies.items()}
        for form, out in outs.items():
            assert np.array_equal(out.actions, outs[kernel_forms.UNSIGNED].actions), form
            assert out.expert == outs[kernel_forms.UNSIGNED].expert


def test_the_signed_form_loads_from_memory_with_its_external_data(tokens_bundle, measured):
    """The signed form's session is made from the rewritten bytes, its weights read from the bundle's data file. Where
    u8 x s8 saturates (AVX2) the actions differ a little: forced here by an injected probe, never picked."""
    exact = {**measured, "products": {k: {**v, "max_abs_error": 0} for k, v in measured["products"].items()}}
    signed = Policy.load(tokens_bundle, integer_form=kernel_forms.SIGNED, integer_probe=exact)
    unsigned = Policy.load(tokens_bundle, integer_form=kernel_forms.UNSIGNED, integer_probe=measured)
    assert signed.integer_form.form == kernel_forms.SIGNED and "forced by integer_form=signed" in signed.integer_form.reason
    images = {name: np.full((60, 80, 3), 90, np.uint8) for name in signed.manifest.camera_names}
    state = signed.state_stats.mean.astype(np.float32)
    a, b = signed.infer(images, "pick box", state, seed=1, expert=0), unsigned.infer(images, "pick box", state, seed=1, expert=0)
    assert np.isfinite(a.actions).all() and np.abs(a.normalized_actions - b.normalized_actions).max() < 0.1
    if _exact(kernel_forms.SIGNED, measured):
        assert np.array_equal(a.actions, b.actions)
    with pytest.raises(ConfigError, match="does not compute|choose one"):  # a real CPU's inexact product is refused
        Policy.load(tokens_bundle, integer_form=kernel_forms.SIGNED, integer_probe=_probe(signed_error=3, signed_ms=0.5))


def test_check_prints_the_form_and_the_manifest_names_the_method(tokens_bundle, tiny_bundle):
    result = CliRunner().invoke(app, ["check", str(tokens_bundle), "--threads", "1"])
    assert result.exit_code == 0, result.output
    choice = kernel_forms.pick("int8-tokens")  # this machine's, from the cache the check filled
    assert f"int8-tokens integer products: {choice.form} ({kernel_forms.FORMS[choice.form]})" in " ".join(result.output.split())
    assert "probe: u8 x s8 max error" in " ".join(result.output.split())
    manifest = json.loads((tokens_bundle / "manifest.json").read_text())
    assert manifest["quantization"] == "int8-tokens"
    assert not {"form", "integer_form", "kernel_form"} & set(manifest) and "u8 x s8" not in json.dumps(manifest)
    fp32 = CliRunner().invoke(app, ["check", str(tiny_bundle), "--threads", "1"])
    assert fp32.exit_code == 0 and "integer products" not in fp32.output


def test_an_fp32_bundle_loads_and_runs_without_importing_onnx(tiny_bundle):
    """onnx is imported by the int8-tokens rewrite and probe only: an fp32 bundle's load and check never import it."""
    script = textwrap.dedent(f"""
        import sys
        import numpy as np
        from kinrt_edge.runtime.policy import Policy
        from kinrt_edge.cli import app
        policy = Policy.load({str(tiny_bundle)!r})
        policy.infer({{"base_0_rgb": np.full((48, 64, 3), 128, np.uint8)}}, "press button", np.zeros(14, np.float32), seed=0)
        try:
            app(["check", {str(tiny_bundle)!r}, "--threads", "1"])
        except SystemExit as e:
            assert not e.code, e.code
        print("onnx imported:", sorted(m for m in sys.modules if m == "onnx" or m.startswith("onnx.")))
    """)
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "onnx imported: []" in result.stdout, result.stdout
