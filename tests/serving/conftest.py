"""The tiny exported bundle's policy (ONNX Runtime), loaded once; the helpers are in serving_helpers.py."""

from __future__ import annotations

import pytest

from kinrt_edge.runtime.policy import Policy


@pytest.fixture(scope="session")
def tiny_policy(tiny_bundle) -> Policy:
    return Policy.load(tiny_bundle, threads=1)
