"""The ``monoforce`` command line.

Each sub-command lives in its own module of this package and is imported only
when it is invoked, so ``monoforce --help`` stays fast and one broken
sub-command cannot break the others.

Errors: every sub-command runs inside :meth:`LazyGroup.invoke`, which turns a failure into one line on
stderr and exit status 1 -- a :class:`~monoforce.errors.MonoforceError` (bad data, config or input), an
unreadable or corrupt file (``OSError``, ``UnicodeDecodeError``, YAML errors, refused or broken pickles,
truncated archives) and, as a last resort, any other exception (then marked as a likely bug). The
Python traceback is printed only with ``monoforce --debug ...`` or ``MONOFORCE_DEBUG=1``.
"""
from __future__ import annotations

import importlib
import os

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


#: environment variable that, like ``--debug``, shows the full traceback of a failure
DEBUG_ENV = "MONOFORCE_DEBUG"
_MAX_MESSAGE = 600  # characters of one error line (torch's unpickling messages run to pages)


def _debug_wanted(ctx) -> bool:
    env = os.environ.get(DEBUG_ENV, "").strip().lower() in ("1", "true", "yes", "on")
    return env or bool(ctx.meta.get("monoforce.debug"))


def error_line(exc: BaseException) -> str:
    """One line describing a failure for the command line (the file it concerns, when known)."""
    import pickle
    import zipfile

    from ..errors import MonoforceError

    if isinstance(exc, MonoforceError):
        text = str(exc)
    elif isinstance(exc, UnicodeDecodeError):
        text = (f"a file that should be text is not UTF-8 ({exc.reason} at byte {exc.start}); it is binary or "
                f"corrupt")
    elif isinstance(exc, OSError):
        name = exc.filename if exc.filename is not None else ""
        text = f"{name}: {exc.strerror or exc}" if name else f"{type(exc).__name__}: {exc}"
    elif type(exc).__module__.startswith("yaml"):
        text = f"not valid YAML: {exc}"
    elif isinstance(exc, pickle.UnpicklingError):
        text = f"refused to load a pickled file: {exc}"
    elif isinstance(exc, (zipfile.BadZipFile, EOFError)):
        text = f"a file is truncated or not in the expected format ({type(exc).__name__}: {exc})"
    else:
        text = (f"unexpected {type(exc).__name__}: {exc} (this looks like a bug in monoforce; rerun with "
                f"--debug or {DEBUG_ENV}=1 for the traceback)")
    text = " ".join(str(text).split())  # one line
    return text if len(text) <= _MAX_MESSAGE else text[: _MAX_MESSAGE - 3] + "..."


class LazyGroup(click.Group):
    def invoke(self, ctx):
        try:
            return super().invoke(ctx)
        except (click.exceptions.ClickException, click.exceptions.Exit, click.exceptions.Abort):
            raise
        except Exception as exc:  # noqa: BLE001 - the one place where failures become one line
            if _debug_wanted(ctx):
                raise
            raise click.ClickException(error_line(exc)) from None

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
@click.option("--debug", is_flag=True, help=f"Show the full traceback of a failure (or set {DEBUG_ENV}=1).")
@click.pass_context
def main(ctx, debug):
    """MonoForce: physics-informed robot-terrain interaction from cameras."""
    ctx.meta["monoforce.debug"] = debug


if __name__ == "__main__":  # pragma: no cover
    main()
