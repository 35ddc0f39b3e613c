"""``monoforce ros``: ROS 1 / ROS 2 bag import and export (no ROS install needed)."""
from __future__ import annotations

import sys

import click


def _bag_error(bag, exc):
    """A one-line error for a BAG that rosbags cannot open (not a bag, a ROS 2 folder without metadata.yaml ...)."""
    from pathlib import Path

    hint = ""
    if Path(bag).is_file() and Path(bag).suffix != ".bag":
        hint = "; a ROS 1 bag file must be named *.bag (rename it), a ROS 2 bag is a folder"
    return click.ClickException(f"cannot read {bag} as a ROS 1 .bag file or a ROS 2 bag folder "
                                f"({type(exc).__name__}: {exc}){hint}")


def _load_npz(path, option):
    """All arrays of the npz file at PATH, or a one-line error naming OPTION."""
    import numpy as np

    try:
        d = np.load(path)
        if not hasattr(d, "files"):  # a .npy: one array, no layer names
            raise click.ClickException(f"{option} {path} must be an .npz file of named arrays, got a single array")
        with d:
            return {k: d[k] for k in d.files}
    except click.ClickException:
        raise
    except Exception as exc:  # truncated zip, not an npz, pickled objects
        raise click.ClickException(f"{option} {path} is not a readable .npz file ({type(exc).__name__}: {exc})") from None


@click.group("ros")
def ros():
    """ROS 1/2 bag import (to the dataset layout) and export (GridMap, Path)."""


def _exists_error(path, what="bag"):
    return click.ClickException(f"{what} {path} already exists; pass --overwrite to replace it")


def _ros1_name(out, version):
    """OUT with the .bag suffix a ROS 1 bag needs (readers tell ROS 1 from ROS 2 by it)."""
    from pathlib import Path

    p = Path(out)
    if version == 1 and p.suffix != ".bag":
        p = p.with_name(p.name + ".bag")
        click.echo(f"note: a ROS 1 bag is a *.bag file; writing {p}", err=True)
    return p


_METADATA_HELP = ("ROS 2 metadata.yaml version: 8 is read by ROS 2 Jazzy and newer, 9 only by newer rosbag2 "
                  "(Kilted, Rolling); for Humble see docs/ros.md. Ignored with --version 1.")


@ros.command("import-bag")
@click.argument("bag", type=click.Path(exists=True))
@click.argument("out", type=click.Path())
@click.option("--config", "config_path", type=click.Path(exists=True, dir_okay=False),
              help="YAML topic config (see `monoforce ros example-config`). Default: the config a bag of "
                   "`monoforce ros export-sequence` carries; other bags need one.")
@click.option("--robot", default=None, help="Override the robot name of the config.")
@click.option("--overwrite", is_flag=True, help="Replace an existing sequence at OUT.")
@click.option("--progress/--no-progress", default=True, show_default=True)
def import_bag_cmd(bag, out, config_path, robot, overwrite, progress):
    """Convert BAG (ROS 1 .bag file or ROS 2 folder) into the sequence folder OUT."""
    from pathlib import Path

    from monoforce.errors import MonoforceError
    from monoforce.ros.importer import ImportConfig, import_bag, load_import_config

    if (Path(out) / "meta.yaml").exists() and not overwrite:
        raise _exists_error(out, "sequence")
    try:
        cfg = load_import_config(config_path) if config_path else None
        if robot:
            if cfg is None:  # the bag's own config, with the robot replaced
                from rosbags.highlevel import AnyReader

                from monoforce.ros import typestore
                from monoforce.ros.importer import bag_import_config

                p = Path(bag)
                with AnyReader([p], default_typestore=typestore(1 if p.suffix == ".bag" else 2)) as reader:
                    cfg = bag_import_config(reader) or ImportConfig()
            cfg.robot = robot
        report = import_bag(bag, out, cfg, overwrite=overwrite, progress=progress)
    except MonoforceError as exc:
        raise click.ClickException(str(exc)) from None
    except Exception as exc:
        # rosbags' own errors for something that is not a bag (AnyReaderError, a ROS 2 folder without
        # metadata.yaml -> FileNotFoundError); anything else is a bug and keeps its traceback
        if type(exc).__module__.startswith("rosbags") or isinstance(exc, FileNotFoundError):
            raise _bag_error(bag, exc) from None
        raise
    click.echo(str(report))
    import dataclasses

    from monoforce.utils.io import write_summary

    write_summary(out, {"command": "ros import-bag", "bag": str(bag), **dataclasses.asdict(report)})


@ros.command("example-config")
def example_config():
    """Print the documented default import config (YAML), with the topic names that
    `monoforce ros export-sequence` writes (bags of export-sequence need no config)."""
    from monoforce.ros.importer import DEFAULT_IMPORT_CONFIG

    sys.stdout.write(DEFAULT_IMPORT_CONFIG)


@ros.command("info")
@click.argument("bag", type=click.Path(exists=True))
def info(bag):
    """List the topics, types and message counts of BAG."""
    from pathlib import Path

    from rosbags.highlevel import AnyReader

    from monoforce.ros import typestore

    p = Path(bag)
    try:  # both the constructor and open() raise for something that is not a bag
        reader = AnyReader([p], default_typestore=typestore(1 if p.suffix == ".bag" else 2))
        reader.open()
    except Exception as exc:
        raise _bag_error(bag, exc) from None
    try:
        click.echo(f"{p}: ROS {1 if p.suffix == '.bag' else 2}, {reader.duration * 1e-9:.3f} s, "
                   f"{reader.message_count} messages")
        for topic, ti in sorted(reader.topics.items()):
            click.echo(f"  {topic:40s} {ti.msgtype:40s} {ti.msgcount}")
    finally:
        reader.close()


@ros.command("export")
@click.argument("out", type=click.Path())
@click.option("--maps", "maps_path", type=click.Path(exists=True, dir_okay=False),
              help="npz of terrain layers [H,W] (or [N,H,W] with 'stamps' [N] s): predict's terrain.npz, a "
                   "fit-terrain label (its 'mask' blanks cells), plan's costmap.npz, or any named layers "
                   "(geometric_height, support_height, stiffness, damping, friction or aliases hm_geom, "
                   "height_geom, height, ...).")
@click.option("--traj", "traj_path", type=click.Path(exists=True, dir_okay=False),
              help="npz with x [T,3] (or [N,T,3]), R [T,3,3] or q [T,4], t [T] s (relative to the stamp), "
                   "optional stamps [N] s (e.g. predict's trajectory.npz, plan's path.npz).")
@click.option("--resolution", type=float, default=None, help="Cell size, m (default: the npz's resolution or 0.1).")
@click.option("--frame-id", default=None, help="Frame of maps and paths (default: monoforce_map, the sample's "
                                               "gravity-aligned map frame).")
@click.option("--stamp", type=float, default=0.0, show_default=True,
              help="Stamp, s, of maps without 'stamps' (paths without 'stamps' take their maps' stamps).")
@click.option("--prefix", default="/monoforce", show_default=True, help="Topics: PREFIX/terrain, PREFIX/path.")
@click.option("--version", "ros_version", type=click.Choice(["1", "2"]), default="2", show_default=True,
              help="ROS version; a ROS 1 bag is OUT.bag.")
@click.option("--storage", type=click.Choice(["sqlite3", "mcap"]), default="sqlite3", show_default=True)
@click.option("--metadata-version", type=click.Choice(["8", "9"]), default="8", show_default=True, help=_METADATA_HELP)
@click.option("--overwrite", is_flag=True, help="Replace an existing bag at OUT.")
def export(out, maps_path, traj_path, resolution, frame_id, stamp, prefix, ros_version, storage, metadata_version,
           overwrite):
    """Write terrain maps (grid_map_msgs/GridMap) and trajectories (nav_msgs/Path) into the bag OUT."""
    import numpy as np

    from monoforce.errors import MonoforceError
    from monoforce.ros import DEFAULT_MAP_FRAME, gridmap_message, path_message, write_bag
    from monoforce.ros.files import read_map_arrays

    if not maps_path and not traj_path:
        raise click.UsageError("give --maps and/or --traj")
    v = int(ros_version)
    frame_id = frame_id or DEFAULT_MAP_FRAME
    out = _ros1_name(out, v)
    if out.exists() and not overwrite:
        raise _exists_error(out)
    topics = {}
    map_stamps = None
    try:
        if maps_path:
            mf = read_map_arrays(_load_npz(maps_path, "--maps"), f"--maps {maps_path}")
            res = resolution or mf.resolution or 0.1
            n = mf.count
            map_stamps = np.full(n, stamp) if mf.stamps is None else mf.stamps
            if mf.ignored:
                click.echo(f"note: --maps {maps_path}: not map layers, left out: {', '.join(mf.ignored)}", err=True)
            topics[f"{prefix}/terrain"] = [
                gridmap_message({k: a[b] for k, a in mf.layers.items()}, res, frame_id, stamp=float(map_stamps[b]),
                                mask=None if mf.mask is None else mf.mask[b], ros_version=v) for b in range(n)]
        if traj_path:
            tr = _load_npz(traj_path, "--traj")
            if "x" not in tr or ("R" not in tr and "q" not in tr):
                raise click.ClickException(f"--traj {traj_path} must hold 'x' [T, 3] and 'R' [T, 3, 3] or 'q' [T, 4]; "
                                           f"it has {sorted(tr)}")
            x = tr["x"]
            rot = tr["R"] if "R" in tr else tr["q"]
            batched = x.ndim == 3
            xs, rs = (x, rot) if batched else (x[None], rot[None])
            t = tr.get("t")
            if "stamps" in tr:
                stamps = np.asarray(tr["stamps"], dtype=np.float64).reshape(-1)
            elif map_stamps is not None and len(map_stamps) in (len(xs), 1):
                stamps = np.broadcast_to(map_stamps, (len(xs),))  # path b belongs to map b
            elif map_stamps is not None and len(xs) == 1:
                stamps = map_stamps[:1]  # one path: it starts at the first map
            elif map_stamps is not None:
                raise click.ClickException(f"--traj {traj_path} holds {len(xs)} paths and no 'stamps', --maps "
                                           f"{len(map_stamps)} maps: add 'stamps' [{len(xs)}] s to the trajectory file")
            else:
                stamps = np.full(len(xs), stamp)
            if len(stamps) != len(xs):
                raise click.ClickException(f"--traj {traj_path}: 'stamps' has {len(stamps)} entries for {len(xs)} paths")
            topics[f"{prefix}/path"] = [
                path_message(xs[b], rs[b], None if t is None else stamps[b] + t, frame_id, stamp=float(stamps[b]),
                             ros_version=v) for b in range(len(xs))]
        path = write_bag(out, topics, version=v, storage=storage, overwrite=overwrite,
                         metadata_version=int(metadata_version))
    except (MonoforceError, KeyError) as exc:
        raise click.ClickException(f"{type(exc).__name__}: {exc}") from None
    except FileExistsError:
        raise _exists_error(out) from None
    click.echo(f"wrote {path}: " + ", ".join(f"{k} ({len(m)} messages)" for k, m in topics.items()))


@ros.command("export-sequence")
@click.argument("sequence", type=click.Path(exists=True, file_okay=False))
@click.argument("out", type=click.Path())
@click.option("--version", "ros_version", type=click.Choice(["1", "2"]), default="2", show_default=True,
              help="ROS version; a ROS 1 bag is OUT.bag.")
@click.option("--storage", type=click.Choice(["sqlite3", "mcap"]), default="sqlite3", show_default=True)
@click.option("--metadata-version", type=click.Choice(["8", "9"]), default="8", show_default=True, help=_METADATA_HELP)
@click.option("--compressed", is_flag=True, help="Images as png CompressedImage instead of rgb8 Image.")
@click.option("--world-frame", default="odom", show_default=True)
@click.option("--overwrite", is_flag=True, help="Replace an existing bag at OUT.")
@click.option("--progress/--no-progress", default=True, show_default=True)
def export_sequence(sequence, out, ros_version, storage, metadata_version, compressed, world_frame, overwrite,
                    progress):
    """Write the dataset SEQUENCE (images, camera info, clouds, poses, TF, cmd_vel and its import config)
    into the bag OUT; `monoforce ros import-bag OUT SEQ2` reads it back without a config."""
    from monoforce.errors import MonoforceError
    from monoforce.ros import sequence_to_bag

    v = int(ros_version)
    out = _ros1_name(out, v)
    if out.exists() and not overwrite:
        raise _exists_error(out)
    try:
        path = sequence_to_bag(sequence, out, version=v, storage=storage, compressed_images=compressed,
                               world_frame=world_frame, overwrite=overwrite, progress=progress,
                               metadata_version=int(metadata_version))
    except MonoforceError as exc:
        raise click.ClickException(f"{type(exc).__name__}: {exc}") from None
    except FileExistsError:
        raise _exists_error(out) from None
    click.echo(f"wrote {path}")
