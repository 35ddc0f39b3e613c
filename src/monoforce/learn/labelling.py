"""Label a dataset: fit H_t*, W_t through the physics for every sample and write ``SEQ/labels/<stamp>.npz``.

:func:`label_dataset` is what ``monoforce fit-terrain`` runs (the CLI only parses options and prints):

1. find the sequence folders (:func:`monoforce.data.find_sequences`) and, per sequence, the samples
   without a successful label (``ok`` / ``not_converged``; failed labels are retried unless told not to);
2. fit them in batches of one sequence (:func:`monoforce.learn.fit_terrain`) and write each label
   atomically (:func:`monoforce.data.format.write_label`), so an interrupted run resumes where it stopped;
3. return a :class:`LabellingSummary` (also written to ``DATASET/fit_terrain_summary.json``) that counts
   every sample that failed to load or to fit and says what to change.

A sample or sequence that cannot be loaded or fitted never stops the run: it is counted and named.
"""
from __future__ import annotations

import json
import math
import statistics
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from ..data.format import label_path, read_label_status, stamp_to_str, write_label
from ..data.sequence import find_sequences
from ..geometry import GridSpec
from ..utils.io import atomic_write_text
from .fit_terrain import FitConfig, fit_terrain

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

#: the run summary's file name inside DATASET
SUMMARY_FILE = "fit_terrain_summary.json"


def _median(reports: list[dict], key: str, empty=float("nan")):
    """Median of the finite float ``key`` entries of ``reports`` (``empty`` when there are none)."""
    v = [r[key] for r in reports if isinstance(r.get(key), float) and math.isfinite(r[key])]
    return statistics.median(v) if v else empty


def sequence_samples(seq: Path, horizon: float | None = None, grid: GridSpec | None = None):
    """The ``monoforce.data.MonoforceDataset`` of one sequence without images (fitting needs none)."""
    from ..data import MonoforceDataset

    kwargs = {"load_images": False}
    if horizon is not None:
        kwargs["horizon"] = horizon
    if grid is not None:
        kwargs["grid"] = grid
    return MonoforceDataset([seq], **kwargs)


def stamp_name(sample) -> str:
    """A sample's exact stamp name (``Sample.stamp_name``, else made from its stamp)."""
    return getattr(sample, "stamp_name", None) or stamp_to_str(sample.stamp)


def robot_name(sample, seq: Path) -> str:
    """The robot preset of a sample: its own, else the sequence's ``meta.yaml`` (default ``marv``)."""
    name = getattr(sample, "robot", None) or getattr(sample, "robot_name", None)
    if not name:
        import yaml

        name = (yaml.safe_load((seq / "meta.yaml").read_text()) or {}).get("robot", "marv")
    return name


@dataclass
class LabellingSummary:
    """What one :func:`label_dataset` run did.

    Attributes:
        dataset: the folder labelled.
        sequences: sequence folders found.
        to_fit: samples chosen for fitting (after ``every``, skips and ``limit``).
        skipped: samples skipped because their label exists (successful, or failed with ``retry_failed=False``).
        retried: samples refitted because their label recorded a failure or could not be read.
        reports: ``FitResult.report`` of every fitted sample (label written).
        failures: one line per problem (``seq/stamp: what``), in order.
        load_failures: samples or sequences that could not be loaded or fitted (no label written).
        config: the FitConfig used.
        seconds: wall time of the fitting.
    """

    dataset: Path
    sequences: int = 0
    to_fit: int = 0
    skipped: int = 0
    retried: int = 0
    reports: list = field(default_factory=list)
    failures: list = field(default_factory=list)
    load_failures: int = 0
    config: FitConfig = field(default_factory=FitConfig)
    seconds: float = 0.0

    @property
    def n_failed(self) -> int:
        """Load failures plus fitted samples whose status is not a success."""
        return self.load_failures + sum(r["status"] not in SUCCESS for r in self.reports)

    def statuses(self) -> dict:
        """``{status: count}`` over the fitted samples."""
        out = {}
        for r in self.reports:
            out[r.get("status")] = out.get(r.get("status"), 0) + 1
        return out

    def table(self) -> str:
        """The text summary printed by ``monoforce fit-terrain`` (see :func:`summary_table`)."""
        return summary_table(self.reports, self.failures, self.load_failures, self.config.iterations)

    def to_dict(self) -> dict:
        """The JSON summary (statuses, medians, failures, hints, config)."""
        statuses = self.statuses()
        r = self.reports
        return {
            "dataset": str(self.dataset), "fitted": len(r), "skipped": self.skipped, "retried": self.retried,
            "statuses": statuses, "failed_to_load_or_fit": self.load_failures, "failures": self.n_failed,
            "failure_messages": self.failures, "hints": {k: HINTS[k] for k in statuses if k in HINTS},
            "median_dx_before_m": _median(r, "dx_before", None), "median_dx_after_m": _median(r, "dx_after", None),
            "median_dR_before_deg": _median(r, "dR_before_deg", None),
            "median_dR_after_deg": _median(r, "dR_after_deg", None),
            "median_truth_err_lidar_cm": _median(r, "truth_err_lidar_cm", None),
            "median_truth_err_fit_cm": _median(r, "truth_err_fit_cm", None),
            "seconds": self.seconds, "config": self.config.to_dict(),
        }

    def write(self, path=None) -> Path:
        """Write :meth:`to_dict` atomically (default ``DATASET/fit_terrain_summary.json``)."""
        path = Path(path) if path is not None else Path(self.dataset) / SUMMARY_FILE
        atomic_write_text(path, json.dumps(self.to_dict(), indent=2))
        return path


def summary_table(reports: list[dict], failures: list[str], load_failures: int = 0,
                  iterations: int | None = None) -> str:
    """Text summary of a run: n, medians of dx/dR before and after, time per sample, failures
    (``load_failures``: samples or sequences that could not be loaded, counted as failures) and,
    per failing status, what to change."""
    def med(key):
        return _median(reports, key)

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
    lines += [f"  failed: {f}" for f in failures[:20]]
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


def _frame_name(ds, i: int) -> str:
    """Stamp name of sample ``i`` of a one-sequence dataset, without building the sample if possible
    (a sample costs a heightmap)."""
    try:
        s, k = ds.index[i]
        return ds.sequences[s].frame_names[k]
    except (AttributeError, IndexError, TypeError):
        return stamp_name(ds[i])


def _collect_work(summary: LabellingSummary, seqs, horizon, grid, every, overwrite, retry_failed, warn):
    """The samples to fit, ``[(seq, index, stamp name)]``, and each sequence's dataset; counts skipped
    and retried labels and sequences that fail to load into ``summary``."""
    todo, datasets = [], {}
    for seq in seqs:
        try:
            ds = sequence_samples(seq, horizon, grid)
        except Exception as exc:  # noqa: BLE001 - one unreadable sequence must not stop the others
            warn(f"skipping sequence {seq}: {type(exc).__name__}: {exc}")
            summary.failures.append(f"{seq.name}: sequence failed to load: {type(exc).__name__}: {exc}")
            summary.load_failures += 1
            continue
        datasets[seq] = ds
        for i in range(0, len(ds), every):
            name = _frame_name(ds, i)
            lp = label_path(seq, name)
            if not overwrite and lp.exists():
                status = read_label_status(lp)
                if status in SUCCESS or (status is not None and not retry_failed):
                    summary.skipped += 1
                    continue
                summary.retried += 1
            todo.append((seq, i, name))
    return todo, datasets


def _groups(todo: list, batch_size: int):
    """Consecutive runs of ``todo`` from one sequence, at most ``batch_size`` long (fitted together)."""
    k = 0
    while k < len(todo):
        group = [todo[k]]
        while k + len(group) < len(todo) and len(group) < batch_size and todo[k + len(group)][0] == todo[k][0]:
            group.append(todo[k + len(group)])
        k += len(group)
        yield group


def _load_group(summary: LabellingSummary, datasets: dict, group: list):
    """The samples of one group and their stamp names; a sample that fails to load is counted."""
    samples, names = [], []
    for seq, i, name in group:
        try:
            samples.append(datasets[seq][i])
            names.append(name)
        except Exception as exc:  # noqa: BLE001 - a broken sample must not stop the run
            summary.failures.append(f"{seq.name}/{name}: load failed: {type(exc).__name__}: {exc}")
            summary.load_failures += 1
    return samples, names


def _write_results(summary: LabellingSummary, res, seq: Path, names: list, figure) -> None:
    """Write the label (and figure) of every sample of one fitted group; record reports and failures."""
    for b, name in enumerate(names):
        rep = res.report[b]
        write_label(label_path(seq, name), res.label(b))
        summary.reports.append(rep)
        if rep["status"] not in SUCCESS:
            summary.failures.append(f"{seq.name}/{name}: {rep['status']}")
        if figure is not None:
            try:
                figure(res, b, seq / "labels" / "figures" / f"{name}.png", f"{seq.name} {name}")
            except Exception as exc:  # noqa: BLE001 - a figure is never worth a lost label
                summary.failures.append(f"{seq.name}/{name}: figure failed: {exc}")


def label_dataset(dataset, config: FitConfig | None = None, grid: GridSpec | None = None,
                  horizon: float | None = None, batch_size: int = 4, limit: int | None = None, every: int = 1,
                  overwrite: bool = False, retry_failed: bool = True, figure: Callable | None = None,
                  progress: bool = True, log: Callable[[str], None] = print,
                  warn: Callable[[str], None] | None = None) -> LabellingSummary:
    """Fit and write the terrain labels of every sample of ``dataset`` (a sequence folder or a folder of them).

    Args:
        config: the fit (default ``FitConfig()``). grid: label grid (default 128 cells x 0.1 m).
        horizon: trajectory horizon in s (default the dataset's).
        batch_size: samples of one sequence fitted together.
        limit: fit at most this many samples (skipped ones not counted).
        every: fit only every k-th frame of each sequence.
        overwrite: refit also samples with a successful label.
        retry_failed: refit samples whose label records a failure (else skip them like successful ones).
        figure: ``figure(result, b, png_path, title)`` draws sample ``b`` of a FitResult into
            ``SEQ/labels/figures/<stamp>.png`` (e.g. :func:`monoforce.viz.figures.plot_fit`); None: no figures.
        progress: show a progress bar. log / warn: where the start line and problems are reported.

    Returns:
        the :class:`LabellingSummary` (also written to ``DATASET/fit_terrain_summary.json``).

    Raises:
        DataFormatError: when ``dataset`` holds no sequence folder.
    """
    import torch
    from tqdm import tqdm

    from ..errors import DataFormatError
    from ..physics import Robot

    cfg = config or FitConfig()
    grid = grid or GridSpec(0.1, 128)
    warn = warn or log
    seqs = find_sequences(dataset)
    if not seqs:
        raise DataFormatError(f"no sequence folder (with meta.yaml, or calibration/ and images/ or clouds/) "
                              f"found in {dataset}")
    summary = LabellingSummary(Path(dataset), sequences=len(seqs), config=cfg)
    todo, datasets = _collect_work(summary, seqs, horizon, grid, every, overwrite, retry_failed, warn)
    todo = todo if limit is None else todo[:limit]
    summary.to_fit = len(todo)
    log(f"{len(seqs)} sequence(s), {len(todo)} sample(s) to fit, {summary.skipped} already labelled (skipped)"
        + (f", {summary.retried} failed or unreadable label(s) retried" if summary.retried else "")
        + f"; strategy {cfg.strategy}, {cfg.iterations} iterations")
    robots = {}
    t0 = time.perf_counter()
    bar = tqdm(total=len(todo), unit="sample", dynamic_ncols=True, disable=not progress)
    for group in _groups(todo, batch_size):
        seq = group[0][0]
        samples, names = _load_group(summary, datasets, group)
        bar.update(len(group) - len(samples))
        if not samples:
            continue
        try:
            rname = robot_name(samples[0], seq)
            if rname not in robots:
                robots[rname] = Robot.preset(rname)
            res = fit_terrain(samples, robots[rname], cfg, grid=grid)
        except Exception as exc:  # noqa: BLE001 - counted with the samples that could not be processed
            summary.failures += [f"{seq.name}/{name}: fit failed: {type(exc).__name__}: {exc}" for name in names]
            summary.load_failures += len(names)
            bar.update(len(samples))
            continue
        _write_results(summary, res, seq, names, figure)
        bar.update(len(samples))
        bar.set_postfix(dx=f"{_median(summary.reports, 'dx_after'):.3f}")
        del res
        if torch.cuda.is_available():
            torch.cuda.empty_cache()
    bar.close()
    summary.seconds = time.perf_counter() - t0
    summary.write()
    return summary
