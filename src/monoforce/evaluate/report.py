"""Tables I-III of the paper as Markdown and JSON, and the HTML/Markdown report."""
from __future__ import annotations

import html
import json
import math
from pathlib import Path

from ..utils.io import atomic_write_text

METHODS = {
    # key: (input, terrain encoder) as the paper's table rows
    "lidar_interp": ("point cloud", "H_g interp. (lidar heightmap + hole interpolation)"),
    "lidar_completion": ("point cloud", "H_g pred. (learned lidar completion)"),
    "lss_geom": ("RGB images", "H_g, LSS (geometrical loss only)"),
    "monoforce": ("RGB images", "H_t, MonoForce"),
    "flat_ground": ("none", "flat ground at the robot's level (baseline)"),
    "oracle": ("world truth", "true support terrain (upper bound)"),
}
ABLATION = {
    "monoforce": "Geom. H est. + Terrain est. + ∇physics",
    "lss_geom": "Geom. H est. + ∇physics",
    "monoforce_no_geom": "Terrain est. + ∇physics (trained without L_g)",
    "flat_ground": "no estimate: flat ground at the robot's level + ∇physics (baseline)",
}
IMAGE_METHODS = ("monoforce", "lss_geom", "monoforce_no_geom")
"""The rows predicted from camera images (each is compared with ``flat_ground`` in the verdict)."""
CLEAR_WIN = 0.5
"""An image row *clearly* beats flat ground when its Δx is at most this fraction of flat ground's."""
SPLIT_TITLES = {
    "rigid": "Table I: trajectory estimation accuracy on the rigid split (RELLIS-3D-like)",
    "vegetation": "Table II: trajectory estimation accuracy on the vegetation split (RobinGas-like)",
}


def _fmt(mean: float, std: float | None, digits: int) -> str:
    if mean is None or (isinstance(mean, float) and math.isnan(mean)):
        return "n/a"
    s = f"{mean:.{digits}f}"
    if std is not None and not math.isnan(std) and std > 0:
        s += f" ± {std:.{digits}f}"
    return s


def aggregate_seeds(per_seed: list[dict]) -> dict:
    """``[{split: {method: summary}}] -> {split: {method: {key: mean, key_std: std}}}`` over seeds."""
    out: dict = {}
    for res in per_seed:
        for split, methods in res.items():
            for method, summary in methods.items():
                out.setdefault(split, {}).setdefault(method, []).append(summary)
    agg: dict = {}
    for split, methods in out.items():
        for method, runs in methods.items():
            row = {}
            for key in runs[0]:
                vals = [r[key] for r in runs if isinstance(r.get(key), (int, float))]
                if not vals:
                    continue
                finite = [v for v in vals if not math.isnan(v)]
                mean = sum(finite) / len(finite) if finite else float("nan")
                std = (sum((v - mean) ** 2 for v in finite) / (len(finite) - 1)) ** 0.5 if len(finite) > 1 else 0.0
                row[key] = mean
                row[key + "_std"] = std
            row["seeds"] = len(runs)
            agg.setdefault(split, {})[method] = row
    return agg


def metrics_json(agg: dict) -> dict:
    """The demo's ``metrics.json`` shape: ``{split: {method: {"dx_m", "dR_deg", "n"}}}``."""
    return {
        split: {m: {"dx_m": float(r["dx_m"]), "dR_deg": float(r["dR_deg"]), "n": int(round(r.get("n", 0)))}
                for m, r in methods.items() if m in METHODS}
        for split, methods in agg.items()
    }


def flat_ground_verdict(agg: dict) -> list[str]:
    """One sentence per split and image row: its Δx and ΔR against the ``flat_ground`` baseline.

    An image model that does not beat a plane at the robot's level has learned nothing useful about
    the terrain from its images. "clearly better" = Δx ≤ ``CLEAR_WIN`` × flat ground's; "better" =
    lower Δx; otherwise "NOT better". Splits without a ``flat_ground`` row are skipped.
    """
    names = {"monoforce": "MonoForce H_t", "lss_geom": "LSS H_g", "monoforce_no_geom": "H_t without L_g"}
    lines = []
    for split, rows in agg.items():
        flat = rows.get("flat_ground")
        if flat is None or not math.isfinite(flat.get("dx_m", float("nan"))):
            continue
        share = flat.get("far_off_share")
        if share is not None and math.isfinite(share):
            terr = flat.get("terrain_off_share")
            terr = (f"; the true support along the path leaves the plane by more than 0.2 m on {terr:.0%}"
                    if terr is not None and math.isfinite(terr) else "")
            lines.append(f"{split.capitalize()}: flat ground is more than 0.2 m off (mean Δx of a sample) on "
                         f"{share:.0%} of the {int(round(flat.get('n', 0)))} test samples{terr} — where seeing the "
                         f"terrain matters.")
        for key in IMAGE_METHODS:
            if key not in rows:
                continue
            r = rows[key]
            ratio = r["dx_m"] / flat["dx_m"] if flat["dx_m"] > 0 else float("inf")
            word = ("clearly better than" if ratio <= CLEAR_WIN else "better than" if ratio < 1.0
                    else "NOT better than")
            flips = f", flip rate {r.get('flip_rate', float('nan')):.2f} vs {flat.get('flip_rate', float('nan')):.2f}"
            lines.append(f"{split.capitalize()}, {names[key]} vs flat ground: Δx {r['dx_m']:.3f} vs "
                         f"{flat['dx_m']:.3f} m ({ratio:.2f}x), ΔR {r['dR_deg']:.2f} vs {flat['dR_deg']:.2f}°"
                         f"{flips} — {word} flat ground (clearly better means Δx ≤ {CLEAR_WIN:g}x).")
    return lines


def table_markdown(agg: dict, split: str) -> str:
    rows = agg.get(split, {})
    lines = [f"### {SPLIT_TITLES.get(split, split)}", "",
             "| input | terrain encoder | τ pred. | Δx [m] | ΔR [deg] | final Δx [m] | flip rate | n |",
             "|---|---|---|---|---|---|---|---|"]
    for key, (inp, enc) in METHODS.items():
        if key not in rows:
            continue
        r = rows[key]
        lines.append(f"| {inp} | {enc} | ∇physics | {_fmt(r['dx_m'], r.get('dx_m_std'), 3)} | "
                     f"{_fmt(r['dR_deg'], r.get('dR_deg_std'), 2)} | {_fmt(r.get('final_dx_m'), r.get('final_dx_m_std'), 3)} | "
                     f"{_fmt(r.get('flip_rate'), None, 2)} | {int(round(r.get('n', 0)))} |")
    flat = rows.get("flat_ground", {})
    if flat.get("far_off_share") is not None and math.isfinite(flat["far_off_share"]):
        lines += ["", f"Flat ground is more than 0.2 m off on {_fmt(100 * flat['far_off_share'], 100 * flat.get('far_off_share_std', 0.0), 0)} % "
                      f"of the test samples (mean Δx of a sample > 0.2 m)."]
        if flat.get("terrain_off_share") is not None and math.isfinite(flat["terrain_off_share"]):
            lines[-1] += (f" The true support along the path leaves the plane by more than 0.2 m on "
                          f"{_fmt(100 * flat['terrain_off_share'], 100 * flat.get('terrain_off_share_std', 0.0), 0)} %.")
    return "\n".join(lines) + "\n"


def ablation_markdown(agg: dict, split: str = "vegetation") -> str:
    rows = agg.get(split, {})
    lines = [f"### Table III: impact of MonoForce components ({split} split)", "",
             "| method | Δx [m] | ΔR [deg] | n |", "|---|---|---|---|"]
    for key, name in ABLATION.items():
        if key in rows:
            r = rows[key]
            lines.append(f"| {name} | {_fmt(r['dx_m'], r.get('dx_m_std'), 3)} | {_fmt(r['dR_deg'], r.get('dR_deg_std'), 2)} | "
                         f"{int(round(r.get('n', 0)))} |")
    return "\n".join(lines) + "\n"


def write_tables(agg: dict, out_dir: Path) -> dict[str, Path]:
    """Write ``tables.md`` and ``tables.json`` (all metrics, mean and std over seeds)."""
    out_dir = Path(out_dir)
    md = "\n".join([table_markdown(agg, s) for s in ("rigid", "vegetation") if s in agg] +
                   [ablation_markdown(agg, "vegetation")] if "vegetation" in agg else
                   [table_markdown(agg, s) for s in agg])
    atomic_write_text(out_dir / "tables.md", md)
    atomic_write_text(out_dir / "tables.json", json.dumps(agg, indent=2, sort_keys=True))
    return {"tables.md": out_dir / "tables.md", "tables.json": out_dir / "tables.json"}


def _md_to_html_table(md: str) -> str:
    """Tiny Markdown subset (### headings, pipe tables, paragraphs) -> HTML."""
    out, in_table = [], False
    for line in md.splitlines():
        if line.startswith("|"):
            cells = [c.strip() for c in line.strip("|").split("|")]
            if all(set(c) <= set("-: ") for c in cells):
                continue
            if not in_table:
                out.append("<table>")
                in_table = True
                out.append("<tr>" + "".join(f"<th>{html.escape(c)}</th>" for c in cells) + "</tr>")
            else:
                out.append("<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in cells) + "</tr>")
            continue
        if in_table:
            out.append("</table>")
            in_table = False
        if line.startswith("### "):
            out.append(f"<h3>{html.escape(line[4:])}</h3>")
        elif line.startswith("## "):
            out.append(f"<h2>{html.escape(line[3:])}</h2>")
        elif line.startswith("# "):
            out.append(f"<h1>{html.escape(line[2:])}</h1>")
        elif line.startswith("!["):
            alt, src = line[2:].split("](", 1)
            out.append(f'<p><img src="{html.escape(src.rstrip(")"))}" alt="{html.escape(alt)}" style="max-width:100%"></p>')
        elif line.strip():
            out.append(f"<p>{html.escape(line)}</p>")
    if in_table:
        out.append("</table>")
    return "\n".join(out)


def write_report(out_dir: Path, title: str, sections: list[tuple[str, str]], figures: list[tuple[str, str]]) -> dict:
    """Write ``report.md`` and ``report.html``.

    Args:
        sections: ``[(heading, markdown body)]``.
        figures: ``[(caption, path relative to out_dir)]``.
    """
    out_dir = Path(out_dir)
    parts = [f"# {title}", ""]
    for heading, body in sections:
        parts += [f"## {heading}", "", body.strip(), ""]
    if figures:
        parts += ["## Figures", ""]
        for caption, rel in figures:
            parts += [f"![{caption}]({rel})", "", caption, ""]
    md = "\n".join(parts)
    atomic_write_text(out_dir / "report.md", md)
    style = ("body{font-family:sans-serif;max-width:1100px;margin:auto;padding:1em}"
             "table{border-collapse:collapse;margin:1em 0}td,th{border:1px solid #999;padding:3px 8px}")
    page = f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title>" \
           f"<style>{style}</style></head><body>{_md_to_html_table(md)}</body></html>"
    atomic_write_text(out_dir / "report.html", page)
    return {"report.md": out_dir / "report.md", "report.html": out_dir / "report.html"}
