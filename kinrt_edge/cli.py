"""The `kinrt-edge` command line (typer).

Each command is a thin wrapper: parse options, call the module that owns the
work, print with rich, turn a KinRTError into one clear message and exit 1.
Training-side commands import `export` (torch) lazily inside the command so
the edge install never needs it.
"""

from __future__ import annotations

import functools
import sys
from pathlib import Path

import typer
from rich.console import Console

from kinrt_edge.errors import KinRTError

app = typer.Typer(add_completion=False, no_args_is_help=True, help=__doc__.splitlines()[0])
console = Console(stderr=True)


def clear_errors(fn):
    """Print a KinRTError as one line and exit 1 instead of a traceback."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except KinRTError as err:
            console.print(f"[bold red]error:[/] {err}")
            raise typer.Exit(1) from None

    return wrapper


@app.callback()
def _commands() -> None:
    # A callback keeps `kinrt-edge <command>` a group even while only one command exists.
    pass


@app.command()
@clear_errors
def cluster(
    data: Path = typer.Argument(..., help="Dataset folder written by `kinrt-edge collect`."),
    k: int = typer.Option(4, "--k", min=1, help="Number of kinematic archetypes (= MoE experts)."),
    output: Path = typer.Option(Path("labels.npz"), "-o", "--output", help="Labels file to write."),
    source: str = typer.Option(
        "action+velocity", help="What to cluster: action+velocity (the paper's), action, velocity, or task."
    ),
    seed: int = typer.Option(0, help="Seed of the K-means initialisation and the fit subsample."),
    pca_dim: int = typer.Option(64, min=1, help="PCA dimensions before K-means."),
    max_fit_frames: int = typer.Option(50_000, min=1, help="Fit on at most this many frames; label all."),
) -> None:
    """Kinematic archetype clustering of every frame's 50-step action chunk into router labels."""
    try:
        import sklearn  # noqa: F401  (training extra)
        from export import clustering
    except ImportError as err:
        raise KinRTError(f"`cluster` needs the training extras ({err.name} is missing): "
                         "pip install 'kinrt-edge[export]'") from None
    from kinrt_edge.dataset import DemoDataset

    dataset = DemoDataset(data)
    with console.status(f"clustering {len(dataset)} frames of {len(dataset.episodes)} episodes"):
        try:
            result, chunks = clustering.cluster_dataset(
                dataset, k, source=source, seed=seed, pca_dim=pca_dim, max_fit_frames=max_fit_frames
            )
        except ValueError as err:
            raise typer.BadParameter(str(err)) from None
    clustering.save_labels(output, result)
    out = Console()
    motions = clustering.describe_clusters(result, chunks, dataset.meta.control_hz)
    for table in clustering.report_tables(result, motions):
        out.print(table)
    if result.model is not None:
        kept = result.model.pca_explained_variance_ratio.sum()
        out.print(f"PCA {len(result.model.pca_components)} dims keep {100 * kept:.1f} % of the variance")
    out.print(f"wrote {output}")


def main() -> None:  # python -m kinrt_edge.cli
    app()


if __name__ == "__main__":
    sys.exit(main())
