"""The training side, reached through entry points: the edge runtime never imports `export/`.

Two groups, declared by the package that provides them (here `export/`, in pyproject.toml), the way
pytest plugins and python-can interfaces are found:

    kinrt_edge.commands   a function `register(app)` that adds its typer commands to the `kinrt-edge` CLI
                          (init-checkpoint, cluster, train, export)
    kinrt_edge.training   an object with the training-side services the edge commands use:
                            torch_policy(checkpoint, steps, threads) -> a policy with the runtime's `infer`
                            torch_settings() -> dict          (torch build and threads, for bench reports)
                            random_checkpoint(preset, layers, path)
                            export(checkpoint, out_dir, steps, progress) -> Manifest
                            quantize(bundle, out_dir, method, progress) -> Manifest   (method: QUANTIZATIONS)

When the training extra is not installed, whatever needs it fails with one line naming the install.
"""

from __future__ import annotations

import sys
from importlib.metadata import entry_points
from typing import Any

from kinrt_edge.core.errors import KinRTError

COMMANDS = "kinrt_edge.commands"
TRAINING = "kinrt_edge.training"
INSTALL_HINT = "pip install 'kinrt-edge[export]'"


class MissingExtraError(KinRTError):
    """A command needs the training side (torch, onnx, scikit-learn), which is not installed."""


def missing_extra(what: str, err: ImportError) -> MissingExtraError:
    missing = getattr(err, "name", None) or str(err)
    return MissingExtraError(f"{what} needs the training extra ({missing} is not installed): {INSTALL_HINT}")


def register_commands(app) -> None:
    """Let every installed `kinrt_edge.commands` entry point add its commands to the app. A provider that
    cannot be imported (a broken install) costs its own commands, never the edge ones (`check`, `run --robot`)."""
    for ep in entry_points(group=COMMANDS):
        try:
            register = ep.load()
        except ImportError as err:
            print(f"kinrt-edge: the {ep.name!r} commands are unavailable ({err}); reinstall with {INSTALL_HINT}", file=sys.stderr)
            continue
        register(app)


def training_side(what: str) -> Any:
    """The installed `kinrt_edge.training` provider; `what` names the feature asking, for the error."""
    found = list(entry_points(group=TRAINING))
    if not found:
        raise MissingExtraError(f"{what} needs the training side, which is not installed: {INSTALL_HINT}")
    try:
        return found[0].load()
    except ImportError as err:
        raise missing_extra(what, err) from None
