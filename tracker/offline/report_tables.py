"""The accuracy report's tables, from its content dict (tracker/offline/report.py
report_content): Markdown, and the same as HTML without a Markdown library."""

from __future__ import annotations

import html

STAT_KEYS = ["n", "median_mm", "mean_mm", "p90_mm", "p96_mm", "p99_mm", "max_mm", "pct_under_1mm", "pct_under_3mm", "pct_under_10mm"]
STAT_HEAD = ["n", "median (mm)", "mean (mm)", "p90 (mm)", "p96 (mm)", "p99 (mm)", "max (mm)", "% < 1 mm", "% < 3 mm", "% < 10 mm"]


def _fmt(v) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.3f}"
    if isinstance(v, list):
        return "(" + ", ".join(_fmt(x) for x in v) + ")"
    return str(v)


def tables_md(content: dict) -> list[str]:
    out = []
    out.append("## Error statistics (per joint and overall)\n")
    out.append("| run | joint | " + " | ".join(STAT_HEAD) + " |")
    out.append("|" + "---|" * (len(STAT_HEAD) + 2))
    for r in content["runs"]:
        for j, s in r["stats_mm"].items():
            out.append(f"| {r['label']} | {j} | " + " | ".join(_fmt(s.get(k)) for k in STAT_KEYS) + " |")
    if any(r["truth_table"] for r in content["runs"]):
        out.append("\n## Truth points (the paper's Table 1 form; positions in mm, relative error per axis in %)\n")
        out.append("| pose | joint | true (mm) | " + " | ".join(f"{r['label']} measured (mm) | {r['label']} rel. error (%)"
                                                         for r in content["runs"]) + " |")
        out.append("|" + "---|" * (3 + 2 * len(content["runs"])) )
        keys = [(t["pose"], t["joint"]) for t in content["runs"][0]["truth_table"]]
        for pose, joint in keys:
            cells = []
            true = None
            for r in content["runs"]:
                t = next((t for t in r["truth_table"] if t["pose"] == pose and t["joint"] == joint), None)
                true = t["true_mm"] if t else true
                cells += [_fmt(t.get("measured_mm")) if t else "-", _fmt(t.get("relative_error_pct")) if t else "-"]
            out.append(f"| {pose} | {joint} | {_fmt(true)} | " + " | ".join(cells) + " |")
    if any(r["jitter"] for r in content["runs"]):
        out.append("\n## Jitter during static holds (standard deviation, mm)\n")
        out.append("| run | pose | joint | n | std x | std y | std z | std 3D |")
        out.append("|---|---|---|---|---|---|---|---|")
        for r in content["runs"]:
            for jt in r["jitter"]:
                sx, sy, sz = jt["std_xyz_mm"]
                out.append(f"| {r['label']} | {jt['pose']} | {jt['joint']} | {jt['n']} | {sx:.4f} | {sy:.4f} | {sz:.4f} | {jt['std_3d_mm']:.4f} |")
    out.append("\n## Coverage (frame sets in which each joint was measured)\n")
    out.append("| run | frame sets | " + " | ".join(sorted({j for r in content["runs"] for j in r["coverage_pct"]})) + " |")
    joints = sorted({j for r in content["runs"] for j in r["coverage_pct"]})
    out.append("|" + "---|" * (2 + len(joints)))
    for r in content["runs"]:
        out.append(f"| {r['label']} | {r['frame_sets']} | " + " | ".join(f"{r['coverage_pct'].get(j, 0):.1f}%" for j in joints) + " |")
    if content["rig"]:
        out.append("\n## Rig calibration\n")
        out.append("| camera | reprojection error (px) | distance from origin (m) |")
        out.append("|---|---|---|")
        for c in content["rig"]:
            out.append(f"| {c['camera']} | {_fmt(c['reprojection_error_px'])} | {c['distance_from_origin_m']:.3f} |")
    m = content["meta"]
    if m.get("throughput"):
        out.append("\n## Run\n")
        for label, t in m["throughput"].items():
            out.append(f"- {label}: {t.get('frame_sets')} frame sets in {t.get('wall_s', 0):.1f} s "
                       f"({t.get('frame_sets_per_s', 0):.1f} frame sets/s)")
    return out


def md_to_html_tables(lines: list[str]) -> str:
    """The Markdown tables and headings above, as HTML (no Markdown library needed)."""
    out, in_table = [], False
    for line in lines:
        for sub in line.split("\n"):
            s = sub.strip()
            if s.startswith("|") and s.endswith("|"):
                cells = [c.strip() for c in s.strip("|").split("|")]
                if all(set(c) <= set("-") for c in cells):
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
            if s.startswith("## "):
                out.append(f"<h2>{html.escape(s[3:])}</h2>")
            elif s.startswith("- "):
                out.append(f"<p>{html.escape(s[2:])}</p>")
            elif s:
                out.append(f"<p>{html.escape(s)}</p>")
    if in_table:
        out.append("</table>")
    return "\n".join(out)
