import json

from monoforce.evaluate.report import aggregate_seeds, flat_ground_verdict, metrics_json, write_report, write_tables


def _summary(dx, dR, n=10, far=0.0):
    return {"dx_m": dx, "dR_deg": dR, "final_dx_m": 2 * dx, "flip_rate": 0.0, "far_off_share": far, "n": n,
            "n_poses": 10 * n}


def test_tables_and_metrics_json(tmp_path):
    seeds = [
        {"rigid": {"lidar_interp": _summary(0.10, 4.0), "monoforce": _summary(0.12, 4.5)},
         "vegetation": {"lidar_interp": _summary(0.30, 6.0), "monoforce": _summary(0.08, 2.5),
                        "lss_geom": _summary(0.2, 5.0), "monoforce_no_geom": _summary(0.09, 2.6)}},
        {"rigid": {"lidar_interp": _summary(0.14, 4.4), "monoforce": _summary(0.12, 4.5)},
         "vegetation": {"lidar_interp": _summary(0.32, 6.2), "monoforce": _summary(0.10, 2.7),
                        "lss_geom": _summary(0.22, 5.2), "monoforce_no_geom": _summary(0.11, 2.8)}},
    ]
    agg = aggregate_seeds(seeds)
    assert abs(agg["rigid"]["lidar_interp"]["dx_m"] - 0.12) < 1e-9
    assert agg["rigid"]["lidar_interp"]["dx_m_std"] > 0
    mj = metrics_json(agg)
    assert set(mj) == {"rigid", "vegetation"}
    assert set(mj["vegetation"]) == {"lidar_interp", "monoforce", "lss_geom"}  # ablation-only rows excluded
    assert set(mj["vegetation"]["monoforce"]) == {"dx_m", "dR_deg", "n"}
    paths = write_tables(agg, tmp_path)
    md = paths["tables.md"].read_text()
    assert "Table I" in md and "Table II" in md and "Table III" in md and "0.090 ± 0.014" in md
    assert json.loads(paths["tables.json"].read_text())["vegetation"]["monoforce"]["seeds"] == 2
    rep = write_report(tmp_path, "Demo", [("Results", md)], [("a figure", "figures/x.png")])
    page = rep["report.html"].read_text()
    assert "<table>" in page and "figures/x.png" in page


def test_verdict_compares_every_image_row_with_flat_ground(tmp_path):
    agg = aggregate_seeds([{
        "rigid": {"flat_ground": _summary(0.20, 8.0, far=0.6), "monoforce": _summary(0.08, 3.0), "lss_geom": _summary(0.15, 7.0),
                  "lidar_interp": _summary(0.05, 1.0)},
        "vegetation": {"flat_ground": _summary(0.10, 5.0), "monoforce": _summary(0.12, 5.0),
                       "monoforce_no_geom": _summary(0.04, 2.0)},
    }])
    lines = flat_ground_verdict(agg)
    assert lines[0] == ("Rigid: flat ground is more than 0.2 m off (mean Δx of a sample) on 60% of the 10 test "
                        "samples — where seeing the terrain matters.")
    lines = [x for x in lines if " vs flat ground" in x]
    assert len(lines) == 4  # three image rows over the two splits; lidar is not an image row
    text = "\n".join(lines)
    assert "Rigid, MonoForce H_t vs flat ground: Δx 0.080 vs 0.200 m (0.40x)" in text
    assert "clearly better than flat ground" in lines[0]
    assert "(0.75x)" in lines[1] and "— better than flat ground" in lines[1]
    assert "Vegetation, MonoForce H_t" in lines[2] and "NOT better than flat ground" in lines[2]
    assert "clearly better" in lines[3]
    assert "flat_ground" in metrics_json(agg)["rigid"]
    assert "Flat ground is more than 0.2 m off on 60 % of the test samples" in write_tables(agg, tmp_path)["tables.md"].read_text()
    assert flat_ground_verdict({"rigid": {"monoforce": agg["rigid"]["monoforce"]}}) == []  # no baseline, no verdict
