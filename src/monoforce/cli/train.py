"""``monoforce train CONFIG``: train the terrain encoder (see docs/training.md)."""
from __future__ import annotations

import click


def _shipped() -> str:
    from ..learn.config import CONFIG_DIR

    return ", ".join(sorted(q.stem for q in CONFIG_DIR.glob("*.yaml")))


@click.command("train")
@click.argument("config", default="default")
@click.option("--set", "overrides", multiple=True, metavar="KEY=VALUE",
              help="Override a config field, e.g. --set optim.lr=1e-4 --set data.batch_size=2 (repeatable).")
@click.option("--out-dir", default=None, help="Output folder (overrides out_dir).")
@click.option("--device", default=None, help="auto | cpu | cuda | cuda:N (overrides device).")
@click.option("--no-resume", is_flag=True, help="Start fresh even if OUT_DIR/last.pt exists.")
@click.option("--print-config", is_flag=True, help="Print the resolved config and exit.")
def train(config, overrides, out_dir, device, no_resume, print_config):
    """Train a MonoForce terrain encoder from CONFIG (a YAML file or the name of a shipped config:
    SHIPPED_CONFIGS).

    Writes OUT_DIR/last.pt (exact resume), best.pt (lowest validation L = L_t + lambda_g L_g),
    train.csv, val.csv and config.yaml. Run under `torchrun --nproc_per_node N` for DDP.
    """
    from ..errors import MonoforceError
    from ..learn.config import dump_config, load_config
    from ..learn.train import train as run_train

    ov = list(overrides)
    if out_dir is not None:
        ov.append(f"out_dir={out_dir}")
    if device is not None:
        ov.append(f"device={device}")
    if no_resume:
        ov.append("resume=false")
    try:
        cfg = load_config(config, ov)
        if print_config:
            click.echo(dump_config(cfg), nl=False)
            return
        result = run_train(cfg)
    except MonoforceError as exc:
        raise click.ClickException(str(exc)) from None
    import os

    if int(os.environ.get("RANK", "0")) == 0:
        best = "n/a" if result.best_val is None else f"{result.best_val:.5g}"
        click.echo(f"trained {result.step} steps; best validation L = {best}; checkpoints in {result.out_dir}")
        from ..utils.io import write_summary

        write_summary(result.out_dir, {"command": "train", "config": config, "overrides": ov, "steps": result.step,
                                       "best_validation_loss": result.best_val,
                                       "files": ["last.pt", "best.pt", "train.csv", "val.csv", "config.yaml"]})


train.help = train.help.replace("SHIPPED_CONFIGS", _shipped())
