"""``monoforce evaluate``: Tables I-III, figures and metrics on existing test splits and checkpoints."""
from __future__ import annotations

import json
from pathlib import Path

import click


@click.command("evaluate")
@click.option("--rigid", "rigid", multiple=True, type=click.Path(exists=True, file_okay=False),
              help="Rigid test split: sequence folder(s) or a folder of sequences (repeatable).")
@click.option("--vegetation", "vegetation", multiple=True, type=click.Path(exists=True, file_okay=False),
              help="Vegetation test split (repeatable).")
@click.option("--model", "model_ckpt", default="synthetic", show_default=True,
              help="MonoForce checkpoint (L_t + λ_g L_g), or 'synthetic' for the shipped one.")
@click.option("--lss", "lss_ckpt", default=None, help="Checkpoint of the model trained with L_g only (LSS row).")
@click.option("--no-geom", "nogeom_ckpt", default=None, help="Checkpoint trained without L_g (ablation row).")
@click.option("--completion", "completion_path", default=None, type=click.Path(exists=True, dir_okay=False),
              help="Lidar completion network (.pt written by the demo).")
@click.option("--horizon", type=float, default=5.0, show_default=True, help="Seconds of trajectory to predict.")
@click.option("--out", "out_dir", type=click.Path(file_okay=False), default="eval_out", show_default=True)
@click.option("--no-figures", is_flag=True, help="Skip the qualitative figures and the wall case.")
def evaluate(rigid, vegetation, model_ckpt, lss_ckpt, nogeom_ckpt, completion_path, horizon, out_dir, no_figures):
    """Evaluate every terrain source through the same physics on the given test splits.

    Writes OUT/tables.md and tables.json (Tables I-III), OUT/metrics.json, OUT/per_sample.json,
    OUT/figures/qualitative_<split>.png (Fig. 5) and OUT/figures/ood_wall.png + ood_wall.json (Fig. 6).
    """
    from monoforce.evaluate.completion import LidarCompletionNet
    from monoforce.evaluate.pipeline import Models, evaluate_splits
    from monoforce.evaluate.report import metrics_json, write_tables, aggregate_seeds
    from monoforce.evaluate.run import EvalConfig
    from monoforce.model import MonoForce
    from monoforce.utils.io import atomic_write_text

    splits = {k: [Path(p) for p in v] for k, v in (("rigid", rigid), ("vegetation", vegetation)) if v}
    if not splits:
        raise click.UsageError("give at least one of --rigid DIR or --vegetation DIR")
    load = lambda p: MonoForce.from_checkpoint(p) if p else None  # noqa: E731
    models = Models(monoforce=load(model_ckpt), lss_geom=load(lss_ckpt), monoforce_no_geom=load(nogeom_ckpt))
    if completion_path:
        from ..utils.torchfile import load_torch_file  # weights_only: plain data, never code

        st = load_torch_file(completion_path, "completion-network checkpoint")
        net = LidarCompletionNet(st["width"], st["height_scale"])
        net.load_state_dict(st["model"])
        models.completion = net.eval()
    grid = models.monoforce.grid
    from tqdm import tqdm

    from monoforce.data.sequence import find_sequences, load_sequence

    # a bar over the frames of all splits (frames without a trajectory or controls are skipped: the bar
    # then ends at the number evaluated)
    frames = sum(len(load_sequence(s)) for paths in splits.values() for p in paths for s in find_sequences(p))
    with tqdm(total=frames, desc="evaluate", unit="sample") as bar:
        res = evaluate_splits(splits, models, Path(out_dir), grid=grid, config=EvalConfig(horizon=horizon),
                              figures=not no_figures, progress=bar.update)
        bar.total = bar.n
        bar.refresh()
    if not no_figures:
        from monoforce.evaluate.ood import wall_case

        imgs = [m for m in (models.monoforce, models.monoforce_no_geom, models.lss_geom) if m is not None]
        ood = wall_case({k: getattr(models, k) for k in ("monoforce", "monoforce_no_geom", "lss_geom")
                         if getattr(models, k) is not None}, models.monoforce.robot,
                        Path(out_dir) / "figures" / "ood_wall.png", imgs[0].image_size or (96, 160), grid=grid)
        atomic_write_text(Path(out_dir) / "ood_wall.json", json.dumps(ood, indent=2))
        click.echo("wall case (Fig. 6): " + ", ".join(f"{k}: blocked={v['blocked']}" for k, v in ood.items()))
    agg = aggregate_seeds([res])
    write_tables(agg, Path(out_dir))
    atomic_write_text(Path(out_dir) / "metrics.json", json.dumps(metrics_json(agg), indent=2, sort_keys=True))
    click.echo((Path(out_dir) / "tables.md").read_text())
    from monoforce.evaluate.report import flat_ground_verdict

    verdict = flat_ground_verdict(agg)
    for line in verdict:
        click.echo(line)
    from monoforce.utils.io import write_summary

    files = ["tables.md", "tables.json", "metrics.json", "per_sample.json"]
    if not no_figures:
        files += ["figures/", "ood_wall.json"]
    write_summary(out_dir, {"command": "evaluate", "splits": {k: [str(p) for p in v] for k, v in splits.items()},
                            "horizon_s": horizon, "files": files + ["summary.json"], "verdict": verdict})
