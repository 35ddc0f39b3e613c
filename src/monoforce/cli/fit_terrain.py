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

import math
import statistics
import time
from pathlib import Path

import click

#: label statuses that count as a successful fit (skipped on the next run)
SUCCESS = ("ok", "not_converged")

#: what a user can do about each failure status of FitResult.report
HINTS = {
    "not_converged": "the loss was still falling at the iteration limit; such labels are usable (the best map "
                     "found, used for training and not counted as failures). For tighter fits raise --iterations: "
                     "on generated worlds 120 let most samples converge but changed the median error against the "
                     "truth only from 9.7 to 9.5 cm, at several times the cost",
    "no_trajectory": "fewer than 2 recorded poses in the horizon: check the sequence's poses/ or lower --horizon",
    "bad_input": "NaN/inf in the recorded poses or controls: repair poses/ or controls/",
    "flipped": "the recorded robot tilts beyond max_tilt_deg (a flip): nothing to fit; raise max_tilt_deg in "
               "--config only if the tilt is real driving",
    "sim_failed": "the rollout on the start map is never finite: check the robot preset and the heightmap",
    "fit_worse": "the fitted map reproduced the drive worse than the lidar map (the label is the lidar map): "
                 "try --strategy single or more --iterations",
}


def label_status(path: Path) -> str | None:
    """The ``status`` stored in a label file, or None when it cannot be read (then it is refitted)."""
    import numpy as np

    try:
        with np.load(path) as z:
            return str(z["status"]) if "status" in z.files else None
    except Exception:  # noqa: BLE001 - a damaged label is simply fitted again
        return None


def _is_sequence(p: Path) -> bool:
    return (p / "meta.yaml").is_file() or (p / "calibration").is_dir()


def find_sequences(dataset) -> list[Path]:
    """One sequence folder, or the sequence folders directly inside ``dataset`` (sorted)."""
    p = Path(dataset)
    if _is_sequence(p):
        return [p]
    return sorted(q for q in p.iterdir() if q.is_dir() and _is_sequence(q))


def _label_path(seq: Path, stamp_name: str) -> Path:
    try:
        from monoforce.data.format import label_path

        return label_path(seq, stamp_name)
    except ImportError:  # pragma: no cover - data layer always has it now
        return seq / "labels" / f"{stamp_name}.npz"


def write_label(path: Path, label: dict) -> None:
    """Atomically write one label ``.npz`` (a reader sees the old file or the complete new one)."""
    import numpy as np

    from monoforce.utils.io import atomic_write

    with atomic_write(path) as f:
        np.savez_compressed(f, **label)


def _load_config(config, overrides: dict):
    import yaml

    from monoforce.learn import FitConfig

    d = {}
    if config:
        d = yaml.safe_load(Path(config).read_text()) or {}
        d = d.get("fit_terrain", d)
    d.update({k: v for k, v in overrides.items() if v is not None})
    return FitConfig.from_dict(d)


def _samples(seq: Path, horizon: float | None, grid=None):
    """The ``monoforce.data.MonoforceDataset`` of one sequence (no images: fitting needs none)."""
    from monoforce.data import MonoforceDataset

    kwargs = {"load_images": False}
    if horizon is not None:
        kwargs["horizon"] = horizon
    if grid is not None:
        kwargs["grid"] = grid
    return MonoforceDataset([seq], **kwargs)


def _stamp_name(sample) -> str:
    name = getattr(sample, "stamp_name", None)
    if name:
        return name
    from monoforce.data.format import stamp_to_str

    return stamp_to_str(sample.stamp)


def _robot_name(sample, seq: Path) -> str:
    name = getattr(sample, "robot", None) or getattr(sample, "robot_name", None)
    if not name:
        import yaml

        name = (yaml.safe_load((seq / "meta.yaml").read_text()) or {}).get("robot", "marv")
    return name


def summary_table(reports: list[dict], failures: list[str], load_failures: int = 0,
                  iterations: int | None = None) -> str:
    """Text summary of a run: n, medians of dx/dR before and after, time per sample, failures
    (``load_failures``: samples or sequences that could not be loaded, counted as failures) and,
    per failing status, what to change."""
    def med(key):
        v = [r[key] for r in reports if isinstance(r.get(key), float) and math.isfinite(r[key])]
        return statistics.median(v) if v else float("nan")

    n = len(reports)
    ok = [r for r in reports if r.get("status") in SUCCESS]
    n_failed = n - len(ok) + load_failures
    rows = [
        ("samples fitted", f"{n}"),
        ("ok / not converged / other", f"{sum(r['status'] == 'ok' for r in reports)} / "
         f"{sum(r['status'] == 'not_converged' for r in reports)} / {n - len(ok)}"),
        ("median dx before -> after (m)", f"{med('dx_before'):.3f} -> {med('dx_after'):.3f}"),
        ("median dR before -> after (deg)", f"{med('dR_before_deg'):.2f} -> {med('dR_after_deg'):.2f}"),
        ("median 1 s chunk dx before -> after (m)", f"{med('dx_chunk_before'):.3f} -> {med('dx_chunk_after'):.3f}"),
    ]
    if any("truth_err_fit_cm" in r for r in reports):
        rows.append(("median |h - h_true| in W_t: lidar -> fit (cm)",
                     f"{med('truth_err_lidar_cm'):.1f} -> {med('truth_err_fit_cm'):.1f}"))
    rows += [
        ("median time per sample (s)", f"{med('seconds'):.2f}"),
        ("failed to load or fit (no label written)", f"{load_failures}"),
        ("failures (load failures + status not ok/not_converged)", f"{n_failed}"),
    ]
    w = max(len(a) for a, _ in rows)
    lines = [f"{a:<{w}}  {b}" for a, b in rows]
    for f in failures[:20]:
        lines.append(f"  failed: {f}")
    if len(failures) > 20:
        lines.append(f"  ... and {len(failures) - 20} more")
    counts = {}
    for r in reports:
        counts[r.get("status")] = counts.get(r.get("status"), 0) + 1
    for status, hint in HINTS.items():
        if counts.get(status):
            extra = f" (this run: {iterations})" if status == "not_converged" and iterations is not None else ""
            lines.append(f"hint: {counts[status]} {status}: {hint}{extra}")
    if load_failures:
        lines.append(f"hint: {load_failures} failed to load: see the messages above; fix the data and rerun "
                     "(labelled samples are skipped, failed ones retried)")
    return "\n".join(lines)


def _write_summary(dataset: Path, reports, failures, load_failures, n_failed, skipped, retried, cfg, seconds):
    """``DATASET/fit_terrain_summary.json``: what this run did (statuses, medians, failures)."""
    import json

    from monoforce.utils.io import atomic_write_text

    def med(key):
        v = [r[key] for r in reports if isinstance(r.get(key), float) and math.isfinite(r[key])]
        return statistics.median(v) if v else None

    statuses = {}
    for r in reports:
        statuses[r["status"]] = statuses.get(r["status"], 0) + 1
    summary = {
        "dataset": str(dataset), "fitted": len(reports), "skipped": skipped, "retried": retried,
        "statuses": statuses, "failed_to_load_or_fit": load_failures, "failures": n_failed,
        "failure_messages": failures, "hints": {k: HINTS[k] for k in statuses if k in HINTS},
        "median_dx_before_m": med("dx_before"), "median_dx_after_m": med("dx_after"),
        "median_dR_before_deg": med("dR_before_deg"), "median_dR_after_deg": med("dR_after_deg"),
        "median_truth_err_lidar_cm": med("truth_err_lidar_cm"), "median_truth_err_fit_cm": med("truth_err_fit_cm"),
        "seconds": seconds, "config": cfg.to_dict(),
    }
    atomic_write_text(dataset / "fit_terrain_summary.json", json.dumps(summary, indent=2))


def plot_fit(res, b: int, out: Path, title: str = "") -> None:
    """Figure of one fitted sample: start map, fitted map, truth (if known) inside W_t, trajectories."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from monoforce.utils.io import atomic_write

    g = res.grid
    m = res.mask[b].cpu().numpy()
    start = (res.lidar_height if res.lidar_height is not None else res.start_height)[b].cpu().numpy()
    fitted = res.height[b].detach().cpu().numpy()
    truth = None if res.truth is None else res.truth[b].cpu().numpy()
    panels = [("lidar map", start), ("fitted H_t*", fitted)]
    if truth is not None:
        panels.append(("true support", truth))
    vals = np.concatenate([p[m] for _, p in panels if m.any()]) if m.any() else start.ravel()
    vmin, vmax = np.nanpercentile(vals, 2), np.nanpercentile(vals, 98)
    n = len(panels) + 1
    fig, axes = plt.subplots(1, n, figsize=(4 * n, 4), constrained_layout=True)
    rec = res.recorded[b]
    for ax, (name, img) in zip(axes, panels):
        shown = np.where(m, img, np.nan)
        im = ax.imshow(shown.T, origin="lower", extent=g.extent, vmin=vmin, vmax=vmax, cmap="terrain")
        ax.contour(np.linspace(g.extent[0], g.extent[1], g.size), np.linspace(g.extent[2], g.extent[3], g.size),
                   m.T.astype(float), levels=[0.5], colors="k", linewidths=0.5)
        ax.plot(rec[:, 0], rec[:, 1], "b-", lw=1)
        ax.set_title(f"{name} in W_t")
        if m.any():  # zoom on W_t
            ii, jj = np.nonzero(m)
            xs, ys = g.cell_centers().numpy()[ii], g.cell_centers().numpy()[jj]
            ax.set_xlim(xs.min() - 0.5, xs.max() + 0.5)
            ax.set_ylim(ys.min() - 0.5, ys.max() + 0.5)
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
    fig.colorbar(im, ax=axes[:-1], shrink=0.8, label="height [m]")
    ax = axes[-1]
    t = res.sim_after["t"][b].cpu().numpy()
    v = res.sim_after["valid"][b].cpu().numpy()
    xb = res.sim_before["x"][b].cpu().numpy()
    xa = res.sim_after["x"][b].cpu().numpy()
    ax.plot(t[v], rec[v, 2], "b-", label="recorded z")
    ax.plot(t[v], xb[v, 2], "g--", label="lidar map z")
    ax.plot(t[v], xa[v, 2], "r-", label="fitted map z")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("z [m]")
    r = res.report[b]
    ax.set_title(f"dx {r['dx_before']:.3f}->{r['dx_after']:.3f} m, dR {r['dR_before_deg']:.1f}->{r['dR_after_deg']:.1f} deg",
                 fontsize=8)
    ax.legend(fontsize=7)
    fig.suptitle(f"{title}  [{r['status']}]")
    out.parent.mkdir(parents=True, exist_ok=True)
    with atomic_write(out) as f:
        fig.savefig(f, format="png", dpi=80)
    plt.close(fig)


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
    import torch
    from tqdm import tqdm

    from monoforce import Robot
    from monoforce.errors import MonoforceError
    from monoforce.learn import fit_terrain as fit

    from monoforce.geometry import GridSpec

    try:
        cfg = _load_config(config, {"strategy": strategy, "iterations": iterations})
    except MonoforceError as exc:
        raise click.ClickException(f"--config {config}: {exc}" if config else str(exc)) from None
    grid = GridSpec(resolution, grid_size)
    seqs = find_sequences(dataset)
    if not seqs:
        raise click.ClickException(f"no sequence folder (with meta.yaml or calibration/) found in {dataset}")
    # collect the work: (seq, dataset, index, stamp name) of samples without a successful label
    todo, skipped, retried = [], 0, 0
    failures, load_failures = [], 0
    datasets = {}
    for seq in seqs:
        try:
            ds = _samples(seq, horizon, grid)
        except Exception as exc:  # noqa: BLE001 - one unreadable sequence must not stop the others
            click.echo(f"skipping sequence {seq}: {type(exc).__name__}: {exc}", err=True)
            failures.append(f"{seq.name}: sequence failed to load: {type(exc).__name__}: {exc}")
            load_failures += 1
            continue
        datasets[seq] = ds
        for i in range(len(ds)):
            if i % every:
                continue
            try:  # the frame's stamp name without building the sample (that costs a heightmap)
                s_, k_ = ds.index[i]
                name = ds.sequences[s_].frame_names[k_]
            except (AttributeError, IndexError, TypeError):
                name = _stamp_name(ds[i])
            lp = _label_path(seq, name)
            if not overwrite and lp.exists():
                status = label_status(lp)
                if status in SUCCESS or (status is not None and not retry_failed):
                    skipped += 1
                    continue
                retried += 1
            todo.append((seq, i, name))
    if limit is not None:
        todo = todo[:limit]
    click.echo(f"{len(seqs)} sequence(s), {len(todo)} sample(s) to fit, {skipped} already labelled (skipped)"
               + (f", {retried} failed or unreadable label(s) retried" if retried else "")
               + f"; strategy {cfg.strategy}, {cfg.iterations} iterations")
    reports, robots = [], {}
    t0 = time.perf_counter()
    bar = tqdm(total=len(todo), unit="sample", dynamic_ncols=True)
    k = 0
    while k < len(todo):
        seq = todo[k][0]
        group = [todo[k]]
        while k + len(group) < len(todo) and len(group) < batch_size and todo[k + len(group)][0] == seq:
            group.append(todo[k + len(group)])
        k += len(group)
        samples, names = [], []
        for _, i, name in group:
            try:
                samples.append(datasets[seq][i])
                names.append(name)
            except Exception as exc:  # noqa: BLE001 - a broken sample must not stop the run
                failures.append(f"{seq.name}/{name}: load failed: {type(exc).__name__}: {exc}")
                load_failures += 1
                bar.update(1)
        if not samples:
            continue
        try:
            rname = _robot_name(samples[0], seq)
            if rname not in robots:
                robots[rname] = Robot.preset(rname)
            res = fit(samples, robots[rname], cfg, grid=grid)
        except Exception as exc:  # noqa: BLE001
            for name in names:
                failures.append(f"{seq.name}/{name}: fit failed: {type(exc).__name__}: {exc}")
            load_failures += len(names)  # no report: counted with the samples that could not be processed
            bar.update(len(samples))
            continue
        for b, name in enumerate(names):
            rep = res.report[b]
            write_label(_label_path(seq, name), res.label(b))
            reports.append(rep)
            if rep["status"] not in SUCCESS:
                failures.append(f"{seq.name}/{name}: {rep['status']}")
            if figures:
                try:
                    out = seq / "labels" / "figures" / f"{name}.png"
                    plot_fit(res, b, out, title=f"{seq.name} {name}")
                except Exception as exc:  # noqa: BLE001 - a figure is never worth a lost label
                    failures.append(f"{seq.name}/{name}: figure failed: {exc}")
        bar.update(len(samples))
        bar.set_postfix(dx=f"{statistics.median([r['dx_after'] for r in reports if math.isfinite(r['dx_after'])] or [float('nan')]):.3f}")
        del res
        torch.cuda.empty_cache() if torch.cuda.is_available() else None
    bar.close()
    click.echo(summary_table(reports, failures, load_failures, cfg.iterations))
    total = time.perf_counter() - t0
    click.echo(f"total {total:.1f} s")
    n_failed = load_failures + sum(r["status"] not in SUCCESS for r in reports)
    _write_summary(Path(dataset), reports, failures, load_failures, n_failed, skipped, retried, cfg, total)
    if n_failed:
        click.echo(f"{n_failed} sample(s) or sequence(s) failed; exit code 1", err=True)
        raise SystemExit(1)
