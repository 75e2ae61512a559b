"""An unmodified openpi-client (from PyPI, in a virtual environment of its own: it pins numpy < 2 and forgets
typing_extensions) gets actions from `kinrt-edge serve`, and its errors as openpi's RuntimeError."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from serving_helpers import aloha_request, observation, serving

CLIENT = textwrap.dedent(
    """
    import json, sys
    import numpy as np
    from openpi_client import websocket_client_policy

    port, npz = int(sys.argv[1]), np.load(sys.argv[2])
    policy = websocket_client_policy.WebsocketClientPolicy(host="127.0.0.1", port=port)
    obs = {"images": {k: npz[k] for k in ("cam_high", "cam_left_wrist", "cam_right_wrist")},
           "state": npz["state"], "prompt": "press the button", "seed": 7}
    first, second = policy.infer(obs), policy.infer(obs)
    try:
        policy.infer({"state": npz["state"], "prompt": "press the button"})
        error = None
    except RuntimeError as err:
        error = str(err)
    after = policy.infer(obs)  # the same connection, after the error
    print(json.dumps({
        "numpy": np.__version__,
        "metadata": policy.get_server_metadata(),
        "actions": [o["actions"].tolist() for o in (first, second, after)],
        "dtype": str(first["actions"].dtype),
        "timing": [sorted(o["server_timing"]) for o in (first, second)],
        "error": error,
    }))
    """
)


@pytest.fixture(scope="session")
def openpi_python(request, tmp_path_factory) -> Path:
    """The venv's python, made once (kept in pytest's cache between runs when the cache is on)."""
    cache = getattr(request.config, "cache", None)
    folder = cache.mkdir("openpi-client-venv") if cache is not None else tmp_path_factory.mktemp("openpi-client-venv")
    python = folder / "bin" / "python"
    done = folder / "installed"
    if not done.is_file():
        subprocess.run([sys.executable, "-m", "venv", "--clear", str(folder)], check=True, timeout=300)
        pip = subprocess.run(
            [str(python), "-m", "pip", "install", "-q", "openpi-client", "typing_extensions"], capture_output=True, text=True, timeout=600
        )
        if pip.returncode != 0:
            # the package index is part of this suite's environment (.ci/run installs from it too): no install, no pass
            pytest.fail(f"pip could not install openpi-client from the package index (rc {pip.returncode}): {pip.stderr.strip()[-500:]}")
        done.write_text("openpi-client typing_extensions\n")
    return python


def test_an_unmodified_openpi_client_gets_the_policys_actions(openpi_python, tiny_policy, tmp_path):
    request = aloha_request(tiny_policy, 1)
    np.savez(tmp_path / "obs.npz", state=request["state"], **request["images"])
    images, prompt, state = observation(tiny_policy, 1)
    local = tiny_policy.infer(images, prompt, state, seed=7)
    (tmp_path / "client.py").write_text(CLIENT)
    with serving(tiny_policy) as port:
        run = subprocess.run(
            [str(openpi_python), str(tmp_path / "client.py"), str(port), str(tmp_path / "obs.npz")],
            capture_output=True,
            text=True,
            timeout=120,
        )
    assert run.returncode == 0, run.stderr[-3000:]
    out = json.loads(run.stdout.strip().splitlines()[-1])
    assert out["numpy"].startswith("1.")  # really openpi-client's own environment, numpy < 2
    assert out["metadata"]["server"] == "kinrt-edge" and out["metadata"]["horizon"] == tiny_policy.manifest.horizon
    assert out["dtype"] == "float32"
    for actions in out["actions"]:
        np.testing.assert_allclose(np.array(actions), local.actions, atol=1e-6)
    assert out["timing"] == [["infer_ms", "queue_ms"], ["infer_ms", "prev_total_ms", "queue_ms"]]
    assert out["error"].startswith("Error in inference server:") and "missing keys ['images']" in out["error"]


KEYED_CLIENT = textwrap.dedent(
    """
    import json, sys
    import websockets
    from openpi_client import websocket_client_policy

    port, key = int(sys.argv[1]), sys.argv[2]
    refused = {}
    for name, api_key in (("without", None), ("wrong", key + "x")):
        try:
            websocket_client_policy.WebsocketClientPolicy(host="127.0.0.1", port=port, api_key=api_key)
        except websockets.InvalidStatus as err:
            refused[name] = err.response.status_code
    policy = websocket_client_policy.WebsocketClientPolicy(host="127.0.0.1", port=port, api_key=key)
    print(json.dumps({"refused": refused, "server": policy.get_server_metadata()["server"]}))
    """
)


def test_openpi_clients_api_key_is_what_a_keyed_server_takes(openpi_python, tiny_policy, tmp_path):
    (tmp_path / "client.py").write_text(KEYED_CLIENT)
    with serving(tiny_policy, api_key="openpi-Key.42") as port:
        run = subprocess.run(
            [str(openpi_python), str(tmp_path / "client.py"), str(port), "openpi-Key.42"], capture_output=True, text=True, timeout=120
        )
    assert run.returncode == 0, run.stderr[-3000:]
    out = json.loads(run.stdout.strip().splitlines()[-1])
    assert out == {"refused": {"without": 401, "wrong": 401}, "server": "kinrt-edge"}
