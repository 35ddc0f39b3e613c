"""``monoforce fit-terrain DATASET``: write terrain labels H_t*, W_t for every sample.

DATASET is one sequence folder or a folder of sequence folders. For each
sample a label file ``SEQ/labels/<stamp>.npz`` is written atomically (keys
``height``, ``mask``, ``stiffness``, ``damping``, ``friction``,
``grid_resolution``, ``grid_size`` and the fit report). Samples that already
have a successful label (status ``ok`` or ``not_converged``) are skipped, so an
interrupted run resumes where it stopped and loses nothing but the batch in
flight; labels of failed samples (``no_trajectory``, ``flipped``, ...) are
fitted again, so fixed data gets its label. The run ends with a summary that
counts every sample that failed to load or fit, says what to change, and the
exit code is 1 when any did.
"""
from __future__ import annotations

from pathlib import Path

import click

# the labelling itself lives in monoforce.learn.labelling and the label files in monoforce.data.format;
# these names stay importable from here
from ..data.format import read_label_status as label_status, write_label  # noqa: F401
from ..data.sequence import find_sequences  # noqa: F401
from ..learn.labelling import HINTS, SUCCESS, label_dataset, summary_table  # noqa: F401


def _load_config(config, overrides: dict):
    """FitConfig from ``--config`` (a YAML of FitConfig fields, optionally under ``fit_terrain:``) and the
    options given on the command line (None = not given)."""
    import yaml

    from monoforce.learn import FitConfig

    d = {}
    if config:
        d = yaml.safe_load(Path(config).read_text()) or {}
        d = d.get("fit_terrain", d)
    d.update({k: v for k, v in overrides.items() if v is not None})
    return FitConfig.from_dict(d)


def _fit_defaults():
    from monoforce.learn import FitConfig

    return FitConfig()


_D = _fit_defaults()


@click.command("fit-terrain")
@click.argument("dataset", type=click.Path(exists=True, file_okay=False))
@click.option("--config", type=click.Path(exists=True, dir_okay=False),
              help="YAML with FitConfig fields (or a 'fit_terrain:' section); options given here override it. "
                   "[default: none, FitConfig's defaults]")
@click.option("--strategy", type=click.Choice(["single", "chunks", "multiple_shooting", "curriculum"]), default=None,
              help="Horizon strategy. chunks: 1 s rollouts from the recorded states, in parallel, the cheapest; "
                   "single shooting is slightly more accurate at several times the cost "
                   f"(docs/terrain_fitting.md). [default: {_D.strategy}]")
@click.option("--iterations", type=click.IntRange(min=0), default=None,
              help=f"Maximal optimiser steps per batch. [default: {_D.iterations}]")
@click.option("--horizon", type=float, default=None,
              help="Trajectory horizon in s. [default: the dataset's, 10 s as in the paper]")
@click.option("--grid-size", type=click.IntRange(min=8), default=128, show_default=True, help="Map cells per side.")
@click.option("--resolution", type=float, default=0.1, show_default=True, help="Map cell size, m.")
@click.option("--batch-size", type=click.IntRange(min=1), default=4, show_default=True, help="Samples fitted together.")
@click.option("--limit", type=click.IntRange(min=0), default=None,
              help="Fit at most N samples (not counting skipped ones). [default: all]")
@click.option("--every", type=click.IntRange(min=1), default=1, show_default=True,
              help="Fit only every k-th frame of each sequence (the others stay unlabelled; L_t skips them).")
@click.option("--overwrite", is_flag=True, help="Refit every sample, also those with a successful label.")
@click.option("--retry-failed/--keep-failed", default=True, show_default=True,
              help="Refit samples whose label records a failure (no_trajectory, flipped, ...), e.g. after the data "
                   "was fixed; --keep-failed skips them like successful ones.")
@click.option("--figures", is_flag=True, help="Also write SEQ/labels/figures/<stamp>.png per sample.")
def fit_terrain(dataset, config, strategy, iterations, horizon, grid_size, resolution, batch_size, limit, every,
                overwrite, retry_failed, figures):
    """Fit terrain labels H_t* and W_t through the physics for every sample of DATASET
    (one sequence folder or a folder of sequences).

    Exit code 1 when any sample or sequence failed to load or to fit (the summary lists them
    and what to change); labels of the others are written.
    """
    from monoforce.errors import MonoforceError
    from monoforce.geometry import GridSpec

    try:
        cfg = _load_config(config, {"strategy": strategy, "iterations": iterations})
    except MonoforceError as exc:
        raise click.ClickException(f"--config {config}: {exc}" if config else str(exc)) from None
    figure = None
    if figures:
        from monoforce.viz.figures import plot_fit as figure
    try:
        summary = label_dataset(dataset, cfg, GridSpec(resolution, grid_size), horizon=horizon, batch_size=batch_size,
                                limit=limit, every=every, overwrite=overwrite, retry_failed=retry_failed,
                                figure=figure, log=click.echo, warn=lambda msg: click.echo(msg, err=True))
    except MonoforceError as exc:
        raise click.ClickException(str(exc)) from None
    click.echo(summary.table())
    click.echo(f"total {summary.seconds:.1f} s")
    if summary.n_failed:
        click.echo(f"{summary.n_failed} sample(s) or sequence(s) failed; exit code 1", err=True)
        raise SystemExit(1)
