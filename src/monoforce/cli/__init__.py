"""The ``monoforce`` command line.

Each sub-command lives in its own module of this package and is imported only
when it is invoked, so ``monoforce --help`` stays fast and one broken
sub-command cannot break the others.
"""
from __future__ import annotations

import importlib

import click

# name -> "module:attribute" of a click command or group
COMMANDS = {
    "simulate": ("monoforce.cli.simulate:simulate", "Simulate a preset robot over a built-in scene or a heightmap."),
    "world": ("monoforce.cli.world:world", "Generate and inspect the synthetic off-road world."),
    "fit-terrain": ("monoforce.cli.fit_terrain:fit_terrain", "Fit terrain labels H_t* through the physics."),
    "train": ("monoforce.cli.train:train", "Train the terrain encoder."),
    "predict": ("monoforce.cli.predict:predict", "Predict terrain and trajectory from camera images."),
    "evaluate": ("monoforce.cli.evaluate:evaluate", "Run the paper's evaluation (Tables I-III)."),
    "demo": ("monoforce.cli.demo:demo", "Whole pipeline on a small synthetic world, with a report."),
    "plan": ("monoforce.cli.plan:plan", "Traversability cost map and best path to a goal."),
    "ros": ("monoforce.cli.ros:ros", "ROS 1/2 bag import and export."),
}


class LazyGroup(click.Group):
    def list_commands(self, ctx):
        return list(COMMANDS)

    def get_command(self, ctx, name):
        if name not in COMMANDS:
            return None
        target, _ = COMMANDS[name]
        module_name, attr = target.split(":")
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as exc:
            if exc.name and exc.name.startswith(module_name.rsplit(".", 1)[0]) and exc.name == module_name:
                return None
            raise
        return getattr(module, attr)

    def format_commands(self, ctx, formatter):
        rows = [(name, help_) for name, (_, help_) in COMMANDS.items()]
        with formatter.section("Commands"):
            formatter.write_dl(rows)


@click.group(cls=LazyGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="monoforce")
def main():
    """MonoForce: physics-informed robot-terrain interaction from cameras."""


if __name__ == "__main__":  # pragma: no cover
    main()
