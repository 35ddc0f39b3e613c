"""One vocabulary across commands: scene names, the default robot, shipped configs, config errors."""
from __future__ import annotations

import re
from pathlib import Path

import pytest
import torch
from click.testing import CliRunner

from monoforce.cli import main
from monoforce.errors import ConfigError

ROOT = Path(__file__).resolve().parents[1]


def _default(command, name):
    cmd = main.get_command(None, command)
    cmd = getattr(cmd, "commands", {}).get("generate", cmd)  # `world` is a group
    return next(p.default for p in cmd.params if p.name == name)


def test_one_default_robot_for_every_command():
    assert {_default(c, n) for c, n in [("simulate", "robot_name"), ("plan", "robot_name"), ("world", "robot"),
                                        ("demo", "robot")]} == {"marv"}


def test_a_scene_name_means_one_terrain_in_simulate_and_plan():
    from monoforce.physics.scenes import SCENES as SIM
    from monoforce.physics.scenes import scene
    from monoforce.plan.scenes import SCENES as PLAN
    from monoforce.plan.scenes import make_scene

    shared = set(SIM) & set(PLAN)
    assert shared == {"flat"}
    assert torch.all(scene("flat", size=48).height == 0) and torch.all(make_scene("flat", size=48).terrain.height == 0)
    for old, new in [("wall", "wall_gap"), ("slope", "ridge"), ("step", "high_step")]:
        with pytest.raises(ConfigError, match=f"now '{new}'"):
            make_scene(old)
    r = CliRunner().invoke(main, ["plan", "--scene", "wall", "--out", "unused"])
    assert r.exit_code == 1 and "now 'wall_gap'" in r.output


def test_train_help_and_docs_list_exactly_the_shipped_configs():
    shipped = sorted(p.stem for p in (ROOT / "src" / "monoforce" / "configs").glob("*.yaml"))
    text = " ".join(CliRunner().invoke(main, ["train", "--help"]).output.split())
    listed = re.search(r"shipped config: ([a-z_, ]+)\)", text).group(1)
    assert sorted(n.strip() for n in listed.split(",")) == shipped
    docs = (ROOT / "docs" / "training.md").read_text()
    m = re.search(r"from `monoforce/configs/`: (.+?)\.", " ".join(docs.split()))
    assert sorted(re.findall(r"`([a-z_]+)`", m.group(1))) == shipped


def test_a_typo_in_set_is_reported_as_the_flag_not_the_shipped_file():
    from monoforce.learn.config import load_config

    with pytest.raises(ConfigError, match=r"^--set optim.epoch=2: unknown key 'optim.epoch'; did you mean 'optim.epochs'"):
        load_config("default", ["optim.epoch=2"])
    with pytest.raises(ConfigError, match=r"^--set data.batch_size=two: 'data.batch_size' must be an integer"):
        load_config("default", ["data.batch_size=two"])
    r = CliRunner().invoke(main, ["train", "--set", "optim.epoch=2", "--print-config"])
    assert r.exit_code == 1 and "--set optim.epoch=2" in r.output and "default.yaml" not in r.output
    assert load_config("default", ["optim.epochs=2"]).optim.epochs == 2


def test_small_planning_scenes_are_refused_or_built():
    from monoforce.plan.scenes import make_scene

    with pytest.raises(ConfigError, match="at least 4 m per side"):
        make_scene("rocks", size=32)
    sc = make_scene("rocks", size=48)  # no room for the extra random rocks: the fixed ones only
    assert float(sc.terrain.height.max()) > 0.3
