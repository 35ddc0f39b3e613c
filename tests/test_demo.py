"""The one-command demo, end to end on a tiny world (about a minute)."""
import json
from pathlib import Path

import pytest


def test_demo_runs_end_to_end_and_writes_metrics(tmp_path):
    from monoforce.evaluate.demo import DemoConfig, run_demo

    cfg = DemoConfig.quick()
    cfg.frames, cfg.drive_seconds = 6, 6.0
    cfg.train_sequences = cfg.val_sequences = cfg.test_sequences = 1
    cfg.pretrain_steps = cfg.finetune_steps = 2
    cfg.completion_steps = 10
    cfg.label_iterations = 3
    cfg.init_from_shipped = False
    metrics = run_demo(tmp_path, cfg)
    on_disk = json.loads((tmp_path / "metrics.json").read_text())
    assert on_disk == json.loads(json.dumps(metrics))
    assert set(on_disk) == {"rigid", "vegetation"}
    for split in on_disk.values():
        assert {"lidar_interp", "lidar_completion", "lss_geom", "monoforce", "flat_ground", "oracle"} <= set(split)
        for row in split.values():
            assert set(row) == {"dx_m", "dR_deg", "n"} and row["n"] > 0
    assert (tmp_path / "report.html").exists() and (tmp_path / "tables.md").exists()
    report = (tmp_path / "report.md").read_text()
    for split in ("Rigid", "Vegetation"):  # the verdict compares every image row with flat ground
        for row in ("MonoForce H_t", "LSS H_g", "H_t without L_g"):
            assert f"{split}, {row} vs flat ground" in report
    # checkpoints are selected on held-out worlds; train vs validation curves are in the report
    import yaml

    run = tmp_path / "seed0" / "runs" / "monoforce-joint"  # the default: one stage on both scenes
    conf = yaml.safe_load((run / "config.yaml").read_text())
    assert {Path(v).parent.name for v in conf["data"]["val"]} == {"rigid-val", "vegetation-val"}
    assert {Path(v).parent.name for v in conf["data"]["train"]} == {"rigid-train", "vegetation-train"}
    assert conf["data"]["feature_cache"] is True
    assert len((run / "val.csv").read_text().splitlines()) >= 2
    assert (tmp_path / "seed0" / "figures" / "training_curves.png").stat().st_size > 5_000
    assert "training_curves.png" in report
    # resuming does not redo finished steps
    run_demo(tmp_path, cfg)


@pytest.mark.parametrize("joint", [False, True])
def test_training_stages_paper_two_or_one_joint(tmp_path, monkeypatch, joint):
    """The paper's two stages (rigid, then vegetation from the rigid stage's best checkpoint, each selected
    on its own scene's validation worlds) or one joint stage on both scenes with both validation sets."""
    import monoforce.learn.train as train_mod
    from monoforce.evaluate.demo import DemoConfig, train_variant

    seen = []

    class Result:
        def __init__(self, out_dir):
            self.out_dir = out_dir

    def fake_train(conf):
        seen.append(conf)
        return Result(conf["out_dir"])

    monkeypatch.setattr(train_mod, "train", fake_train)
    data = {(scene, split): [tmp_path / f"{scene}-{split}" / "s0"] for scene in ("rigid", "vegetation")
            for split in ("train", "val")}
    cfg = DemoConfig(pretrain_steps=7, finetune_steps=5, joint_stage=joint)
    train_variant(cfg, "monoforce", data, tmp_path / "runs", 0, lambda m: None)
    names = lambda confs, key: [[p.split("/")[-2] for p in c["data"][key]] for c in confs]  # noqa: E731
    if joint:
        assert len(seen) == 1 and seen[0]["optim"]["max_steps"] == 12
        assert names(seen, "train") == [["rigid-train", "vegetation-train"]]
        assert names(seen, "val") == [["rigid-val", "vegetation-val"]]
        assert seen[0]["init_from"] is None
    else:
        assert [c["optim"]["max_steps"] for c in seen] == [7, 5]
        assert names(seen, "train") == [["rigid-train"], ["vegetation-train"]]
        assert names(seen, "val") == [["rigid-val"], ["vegetation-val"]]
        assert seen[1]["init_from"].startswith(seen[0]["out_dir"])  # fine-tuned from the rigid stage
    assert all(c["optim"]["scheduler"] == "cosine" and c["model"]["encoder"]["bev_width"] == 16 for c in seen)


def test_training_worlds_can_have_fewer_frames_than_the_test_worlds(tmp_path, monkeypatch):
    """``train_frames`` sets the frames of the training sequences only (more worlds for the same labelled
    frames); validation and test keep ``frames``; every split's drives are generated once."""
    import monoforce.world as world_mod
    from monoforce.evaluate.demo import DemoConfig, generate_worlds

    calls = []

    def fake_generate(out_dir, sequences, frames, **kw):
        calls.append((Path(out_dir).name, sequences, frames))
        for k in range(sequences):
            seq = Path(out_dir) / f"s{len(calls)}_{k}"
            seq.mkdir(parents=True)
            (seq / "meta.yaml").write_text("{}")

    monkeypatch.setattr(world_mod, "generate_dataset", fake_generate)
    cfg = DemoConfig(train_sequences=6, val_sequences=2, test_sequences=3, frames=4, train_frames=1,
                     train_difficulties=(0.3, 0.7))
    out = generate_worlds(cfg, tmp_path, 0, lambda m: None)
    frames = {}
    for name, n, f in calls:
        frames.setdefault(name, set()).add(f)
    assert frames == {f"{s}-{p}": {1 if p == "train" else 4} for s in ("rigid", "vegetation")
                      for p in ("train", "val", "test")}
    assert sum(n for name, n, _ in calls if name == "rigid-train") == 6
    assert [len(out[("rigid", p)]) for p in ("train", "val", "test")] == [6, 2, 3]
    assert DemoConfig().frames_of("train") == DemoConfig().frames == 4  # None: the same as the others
    calls.clear()
    generate_worlds(cfg, tmp_path, 0, lambda m: None)  # complete: nothing is generated again
    assert calls == []


def test_the_demo_model_options_reach_every_image_model(tmp_path, monkeypatch):
    import monoforce.learn.train as train_mod
    from monoforce.evaluate.demo import DemoConfig, train_variant

    seen = []

    class Result:
        def __init__(self, out_dir):
            self.out_dir = out_dir

    monkeypatch.setattr(train_mod, "train", lambda conf: seen.append(conf) or Result(conf["out_dir"]))
    data = {(scene, split): [tmp_path / f"{scene}-{split}" / "s0"] for scene in ("rigid", "vegetation")
            for split in ("train", "val")}
    cfg = DemoConfig(feature_stride=8, lift_upsample=2, depth_step=0.25, depth_point_channels=True,
                     ground_depth_prior=True, traj_weight=0.5, freeze_backbone=False, trunk_lr_scale=0.2, bev_stride=2)
    for name in ("monoforce", "lss_geom", "monoforce_no_geom"):
        train_variant(cfg, name, data, tmp_path / "runs", 0, lambda m: None)
    enc = [c["model"]["encoder"] for c in seen]
    assert [(e["feature_stride"], e["lift_upsample"], e["depth_step"], e["depth_point_channels"],
             e["ground_depth_prior"], e["freeze_backbone"], e["bev_stride"]) for e in enc] == \
        [(8, 2, 0.25, True, True, False, 2)] * 3
    # L_tau for the models that learn H_t (LSS learns the geometry only); the trunk's rate; no cache for a trained trunk
    assert [c["loss"]["traj_weight"] for c in seen] == [0.5, 0.0, 0.5]
    assert {c["optim"]["trunk_lr_scale"] for c in seen} == {0.2} and not any(c["data"]["feature_cache"] for c in seen)
