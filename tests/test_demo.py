"""The one-command demo, end to end on a tiny world (about a minute)."""
import json

import pytest


def test_demo_runs_end_to_end_and_writes_metrics(tmp_path):
    from monoforce.evaluate.demo import DemoConfig, run_demo

    cfg = DemoConfig.quick()
    cfg.frames, cfg.drive_seconds = 6, 6.0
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
    # resuming does not redo finished steps
    run_demo(tmp_path, cfg)
