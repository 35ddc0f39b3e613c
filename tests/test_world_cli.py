"""`monoforce world generate` and `monoforce world show` on a tiny world."""
from click.testing import CliRunner

from monoforce.cli import main


def test_world_generate_and_show(tmp_path):
    out = tmp_path / "ds"
    r = CliRunner().invoke(main, ["world", "generate", "--out", str(out), "--sequences", "1", "--scene", "rigid",
                                  "--seed", "1", "--frames", "2", "--image-size", "24x39", "--world-size", "96",
                                  "--duration", "1.0", "--lidar-beams", "8", "--lidar-azimuths", "64"])
    assert r.exit_code == 0, r.output
    seqs = [p for p in out.iterdir() if (p / "meta.yaml").is_file()]
    assert len(seqs) == 1 and "rigid_s1_000" in r.output
    r = CliRunner().invoke(main, ["world", "show", str(out)])
    assert r.exit_code == 0, r.output
    figdir = tmp_path / "ds_figures"  # beside the dataset, which stays untouched
    figs = sorted(p.name for p in figdir.iterdir())
    assert any(f.endswith("_maps.png") for f in figs) and any(f.endswith("_cameras.png") for f in figs)
    assert not (out / "figures").exists()
    import json

    summary = json.loads((figdir / "summary.json").read_text())
    assert sorted(summary["figures"]) == [f for f in figs if f.endswith(".png")]
    assert json.loads((out / "summary.json").read_text())["sequences"] == ["rigid_s1_000"]
    bad = CliRunner().invoke(main, ["world", "generate", "--out", str(out), "--image-size", "big"])
    assert bad.exit_code != 0 and "HxW" in bad.output
