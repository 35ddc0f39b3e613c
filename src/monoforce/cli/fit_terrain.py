"""``monoforce fit-terrain DATASET``: write terrain labels H_t*, W_t for every sample.

DATASET is one sequence folder or a folder of sequence folders. For each
sample a label file ``SEQ/labels/<stamp>.npz`` is written atomically (keys
``height``, ``mask``, ``stiffness``, ``damping``, ``friction``,
``grid_resolution``, ``grid_size`` and the fit report). Samples that already
have a label file are skipped, so an interrupted run resumes where it
stopped and loses nothing but the batch in flight.
"""
from __future__ import annotations

import math
import statistics
import time
from pathlib import Path

import click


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


def summary_table(reports: list[dict], failures: list[str]) -> str:
    """Text summary of a run: n, medians of dx/dR before and after, time per sample, failures."""
    def med(key):
        v = [r[key] for r in reports if isinstance(r.get(key), float) and math.isfinite(r[key])]
        return statistics.median(v) if v else float("nan")

    n = len(reports)
    ok = [r for r in reports if r.get("status") in ("ok", "not_converged")]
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
        ("failures (status != ok/not_converged)", f"{n - len(ok)}"),
    ]
    w = max(len(a) for a, _ in rows)
    lines = [f"{a:<{w}}  {b}" for a, b in rows]
    for f in failures[:20]:
        lines.append(f"  failed: {f}")
    return "\n".join(lines)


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


@click.command("fit-terrain")
@click.argument("dataset", type=click.Path(exists=True, file_okay=False))
@click.option("--config", type=click.Path(exists=True, dir_okay=False), help="YAML with FitConfig fields (or a 'fit_terrain:' section).")
@click.option("--strategy", type=click.Choice(["single", "chunks", "multiple_shooting", "curriculum"]), default=None,
              help="Horizon strategy (default: chunks, the measured best).")
@click.option("--iterations", type=int, default=None, help="Maximal optimiser steps per batch.")
@click.option("--horizon", type=float, default=None, help="Trajectory horizon in s (default: the dataset's).")
@click.option("--grid-size", type=int, default=128, show_default=True, help="Map cells per side.")
@click.option("--resolution", type=float, default=0.1, show_default=True, help="Map cell size, m.")
@click.option("--batch-size", type=int, default=4, show_default=True, help="Samples fitted together.")
@click.option("--limit", type=int, default=None, help="Fit at most N samples (not counting skipped ones).")
@click.option("--every", type=click.IntRange(min=1), default=1, show_default=True,
              help="Fit only every k-th frame of each sequence (the others stay unlabelled; L_t skips them).")
@click.option("--overwrite", is_flag=True, help="Refit samples that already have a label file.")
@click.option("--figures", is_flag=True, help="Also write SEQ/labels/figures/<stamp>.png per sample.")
def fit_terrain(dataset, config, strategy, iterations, horizon, grid_size, resolution, batch_size, limit, every,
                overwrite, figures):
    """Fit terrain labels H_t* and W_t through the physics for every sample of DATASET."""
    import torch
    from tqdm import tqdm

    from monoforce import Robot
    from monoforce.learn import fit_terrain as fit

    from monoforce.geometry import GridSpec

    cfg = _load_config(config, {"strategy": strategy, "iterations": iterations})
    grid = GridSpec(resolution, grid_size)
    seqs = find_sequences(dataset)
    if not seqs:
        raise click.ClickException(f"no sequence folder (with meta.yaml or calibration/) found in {dataset}")
    # collect the work: (seq, dataset, index, stamp name) of samples without a label
    todo, skipped = [], 0
    datasets = {}
    for seq in seqs:
        try:
            ds = _samples(seq, horizon, grid)
        except Exception as exc:  # noqa: BLE001 - one unreadable sequence must not stop the others
            click.echo(f"skipping sequence {seq}: {type(exc).__name__}: {exc}", err=True)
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
            if not overwrite and _label_path(seq, name).exists():
                skipped += 1
                continue
            todo.append((seq, i, name))
    if limit is not None:
        todo = todo[:limit]
    click.echo(f"{len(seqs)} sequence(s), {len(todo)} sample(s) to fit, {skipped} already labelled (skipped); "
               f"strategy {cfg.strategy}")
    reports, failures, robots = [], [], {}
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
                failures.append(f"{seq.name}/{name}: load failed: {exc}")
                bar.update(1)
        if not samples:
            continue
        rname = _robot_name(samples[0], seq)
        if rname not in robots:
            robots[rname] = Robot.preset(rname)
        try:
            res = fit(samples, robots[rname], cfg, grid=grid)
        except Exception as exc:  # noqa: BLE001
            for name in names:
                failures.append(f"{seq.name}/{name}: fit failed: {type(exc).__name__}: {exc}")
            bar.update(len(samples))
            continue
        for b, name in enumerate(names):
            rep = res.report[b]
            write_label(_label_path(seq, name), res.label(b))
            reports.append(rep)
            if rep["status"] not in ("ok", "not_converged"):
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
    click.echo(summary_table(reports, failures))
    click.echo(f"total {time.perf_counter() - t0:.1f} s")
