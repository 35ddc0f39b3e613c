"""``monoforce demo --out DIR``: the whole method on a small synthetic world, with a report."""
from __future__ import annotations

import click


@click.command("demo")
@click.option("--out", "out_dir", type=click.Path(file_okay=False), default="demo_out", show_default=True,
              help="Output folder (world, labels, runs, figures, report.html, metrics.json).")
@click.option("--quick", is_flag=True, help="A much smaller run (about 2 minutes on 2 CPU cores).")
@click.option("--seeds", default="0", show_default=True, help="Comma-separated seeds; the report shows the spread.")
@click.option("--robot", default="marv", show_default=True, help="Robot preset.")
@click.option("--from-shipped", is_flag=True,
              help="Fine-tune the shipped checkpoint (MonoForce and LSS rows) instead of training every image model "
                   "from the ImageNet trunk with the same budget (the default, a fair comparison).")
def demo(out_dir, quick, seeds, robot, from_shipped):
    """Generate a world, fit terrain labels, train, evaluate, and write DIR/report.html + DIR/metrics.json.

    Re-running with the same DIR resumes: finished steps are skipped.
    """
    from monoforce.evaluate.demo import DemoConfig, run_demo

    cfg = DemoConfig.quick() if quick else DemoConfig()
    try:
        cfg.seeds = [int(s) for s in seeds.split(",") if s.strip()]
    except ValueError:
        raise click.BadParameter(f"--seeds must be comma-separated integers, got {seeds!r}")
    cfg.robot = robot
    cfg.init_from_shipped = from_shipped
    metrics = run_demo(out_dir, cfg)
    for split, methods in metrics.items():
        click.echo(f"{split}: " + ", ".join(f"{m} Δx {r['dx_m']:.3f} m ΔR {r['dR_deg']:.2f}°" for m, r in methods.items()))
    from monoforce.utils.io import write_summary

    write_summary(out_dir, {"command": "demo", "quick": quick, "seeds": cfg.seeds, "robot": robot,
                            "from_shipped": from_shipped, "report": "report.html", "metrics": "metrics.json",
                            "dx_m": {split: {m: r.get("dx_m") for m, r in methods.items()}
                                     for split, methods in metrics.items()},
                            "dR_deg": {split: {m: r.get("dR_deg") for m, r in methods.items()}
                                       for split, methods in metrics.items()}})
