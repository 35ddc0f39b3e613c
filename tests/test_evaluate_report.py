import json

from monoforce.evaluate.report import aggregate_seeds, metrics_json, write_report, write_tables


def _summary(dx, dR, n=10):
    return {"dx_m": dx, "dR_deg": dR, "final_dx_m": 2 * dx, "flip_rate": 0.0, "n": n, "n_poses": 10 * n}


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
