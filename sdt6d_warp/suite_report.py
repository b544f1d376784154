"""The accuracy suite's report: JSON and PNG files, the printed summary, two reports side by side.

  write_report(report, json_path)   the report as JSON and, beside it, the recall curve PNG
                                    (<json stem>_recall.png), both written atomically
  format_report(report)             per level: AP, AP25, AP25mm, the per-object table, recall
                                    by visible fraction, seconds per stage, peak memory
  compare_reports(a, b)             two reports' figures in two columns, level by level and
                                    object by object (objects named by id and part name)
  draw_recall_curve(report, path)   recall at MSSD < 0.2 x diameter against visible fraction,
                                    one line per level (Pillow; no plotting library needed)
"""
from __future__ import annotations

import io
import math
from pathlib import Path

from ._io import atomic_write_bytes
from .metrics.failure_modes import NEAR
from .metrics.report import object_table

LEVEL_COLOURS = {"sparse": (44, 160, 44), "typical": (31, 119, 180), "full": (214, 39, 40)}
STAGES = ("fusion", "forward", "decoding", "icp", "total")
HEADLINE = ("AP", "AP25", "AP25mm")


def recall_png_path(json_path: str | Path) -> Path:
    p = Path(json_path)
    return p.with_name(f"{p.stem}_recall.png")


def write_report(report: dict, json_path: str | Path) -> tuple[Path, Path]:
    """Write the report JSON and its recall curve PNG beside it; returns both paths."""
    from .metrics.results_io import write_scores_json

    json_path = Path(json_path)
    png = recall_png_path(json_path)
    draw_recall_curve(report, png)
    write_scores_json(json_path, {**report, "recall_curve_png": png.name})
    return json_path, png


def read_report(path: str | Path) -> dict:
    """A report JSON written by write_report; ValueError naming the file when it is not one."""
    from .metrics.results_io import read_scores_json

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such report")
    report = read_scores_json(path)
    if not isinstance(report, dict) or "levels" not in report or "suite" not in report:
        raise ValueError(f"{path}: not an accuracy suite report (no 'suite' and 'levels')")
    return report


def level_items(report: dict) -> list:
    """[(name, level report)] in the suite's order (a JSON file keeps its keys sorted)."""
    order = [lv["name"] for lv in report["suite"]["levels"]]
    return [(name, report["levels"][name]) for name in order if name in report["levels"]]


def _f(v, digits: int = 3) -> str:
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.{digits}f}"


def _memory_text(memory: dict) -> str:
    text = f"{memory['bytes'] / 2**20:.0f} MiB ({memory['what']})"
    if "warp_mempool_high_bytes" in memory:
        text += f", Warp memory pool high {memory['warp_mempool_high_bytes'] / 2**20:.0f} MiB"
    return text


def _describe(report: dict) -> str:
    c = report["checkpoint"]
    return (f"{c['path']} (step {c['global_step']}; {c['representation']} at {c['voxel_size'] * 1e3:g} mm, "
            f"{c['cameras']} cameras of {c['image_size'][0]}x{c['image_size'][1]}, {len(c['parts'])} parts)")


def format_report(report: dict) -> str:
    s = report["suite"]
    lines = [f"accuracy suite {s['version']}: {_describe(report)}",
             f"device: {report['device']}" + (f", {report['torch_threads']} torch thread(s)"
                                              if report.get("torch_threads") else "")]
    for name, lv in level_items(report):
        ppb = lv["parts_per_bin"]
        lines += ["", f"== {name}: {lv['bins']} bins of {ppb['min']}-{ppb['max']} parts (mean {ppb['mean']:.1f}), "
                      f"seed {lv['level']['seed']}, {lv['num_gt']} counted GT, {lv['num_estimates']} estimates",
                  "   ".join(f"{k} {_f(lv[k])}" for k in HEADLINE),
                  object_table(lv["per_object"])]
        r = lv["recall_by_visibility"]
        edges = r["bin_edges"]
        lines.append(f"recall at MSSD < {r['threshold']:g} x diameter by visible fraction (reference view):")
        lines.append("  " + " ".join(f"{edges[k]:.1f}-{edges[k + 1]:.1f}".rjust(9) for k in range(len(edges) - 1)))
        lines.append("  " + " ".join(f"{_f(v, 2)} ({n})".rjust(9) for v, n in zip(r["recall"], r["num_gt"])))
        width = max(len(f"{o} {row['name']}") for o, row in lv["per_object"].items())
        for obj in sorted(lv["per_object"], key=int):
            row = lv["per_object"][obj]
            ro = row.get("recall_by_visibility")
            if ro:
                lines.append("  " + " ".join(f"{_f(v, 2)} ({n})".rjust(9) for v, n in zip(ro["recall"], ro["num_gt"]))
                             + f"  {obj} {row['name']}".ljust(width + 2))
        rs = lv["recall_by_support"]
        lines.append("recall of counted GT lying on the floor / resting on other parts: "
                     + " / ".join(f"{_f(rs[w]['recall'], 2)} ({rs[w]['num_gt']})" for w in ("floor", "parts"))
                     + "; by object: " + ", ".join(
                         f"{row['name']} " + "/".join(_f(row["recall_by_support"][w]["recall"], 2) for w in ("floor", "parts"))
                         for _, row in sorted(lv["per_object"].items(), key=lambda kv: int(kv[0]))))
        lines.append(f"why counted GT were not found (an estimate within {NEAR:g} x diameter of it: of its object in a "
                     f"wrong pose, or of another object; else missed):")
        lines.append(failure_table(lv["per_object"]))
        sec = lv["seconds_per_scene"]
        lines.append("seconds per scene (median): " + ", ".join(f"{k} {sec[k]['median']:.3f}" for k in STAGES if k in sec))
        lines.append(f"peak memory: {_memory_text(lv['peak_memory'])}")
    return "\n".join(lines)


def failure_table(per_object: dict) -> str:
    """One row per object: counted GT, found, wrong pose, wrong class (and as what), missed."""
    names = {o: row["name"] for o, row in per_object.items()}
    width = max(len(f"{o} {n}") for o, n in names.items())
    head = "  " + "Object".ljust(width) + "".join(c.rjust(12) for c in ("GT", "found", "wrong pose", "wrong class",
                                                                          "missed")) + "   taken for"
    out = [head]
    for obj in sorted(per_object, key=int):
        f = per_object[obj].get("failures")
        if not f:
            continue
        taken = ", ".join(f"{names.get(str(k), k)} {v}" for k, v in sorted(f["taken_for"].items(), key=lambda kv: -kv[1]))
        out.append("  " + f"{obj} {names[obj]}".ljust(width) + "".join(
            str(f[k]).rjust(12) for k in ("num_gt", "found", "wrong_pose", "wrong_class", "missed")) + "   " + taken)
    return "\n".join(out)


def compare_reports(a: dict, b: dict, label_a: str = "A", label_b: str = "B") -> str:
    """The figures of two reports side by side (B - A in the last column where both have one)."""
    lines = [f"A: {_describe(a)} on {a['device']}", f"B: {_describe(b)} on {b['device']}"]
    if a["suite"]["version"] != b["suite"]["version"]:
        lines.append(f"NOTE: suite versions differ ({a['suite']['version']} vs {b['suite']['version']}): other bins")
    if a["checkpoint"]["parts"] != b["checkpoint"]["parts"] or a["checkpoint"]["image_size"] != b["checkpoint"]["image_size"] \
            or a["checkpoint"]["cameras"] != b["checkpoint"]["cameras"]:
        lines.append("NOTE: the checkpoints differ in parts or rig, so their bins differ too (each is scored in its own)")
    width = 30
    row = lambda label, x, y, digits=3: (label.ljust(width) + _f(x, digits).rjust(10) + _f(y, digits).rjust(10)  # noqa: E731
                                         + (_f(y - x, digits).rjust(10) if x is not None and y is not None else "".rjust(10)))
    for name in dict.fromkeys([n for n, _ in level_items(a)] + [n for n, _ in level_items(b)]):
        la, lb = a["levels"].get(name, {}), b["levels"].get(name, {})
        lines += ["", f"== {name}".ljust(width) + label_a.rjust(10) + label_b.rjust(10) + "B - A".rjust(10)]
        for k in HEADLINE:
            lines.append(row(k, la.get(k), lb.get(k)))
        objects = dict.fromkeys(list(la.get("per_object", {})) + list(lb.get("per_object", {})))
        for obj in sorted(objects, key=int):
            oa, ob = la.get("per_object", {}).get(obj, {}), lb.get("per_object", {}).get(obj, {})
            lines.append(row(f"AP {obj} {oa.get('name') or ob.get('name', '')}", oa.get("AP"), ob.get("AP")))
        ra, rb = la.get("recall_by_visibility"), lb.get("recall_by_visibility")
        if ra and rb:
            edges = ra["bin_edges"]
            for k in range(len(edges) - 1):
                lines.append(row(f"recall, visible {edges[k]:.1f}-{edges[k + 1]:.1f}", ra["recall"][k], rb["recall"][k], 2))
        for k in STAGES:
            sa, sb = la.get("seconds_per_scene", {}).get(k), lb.get("seconds_per_scene", {}).get(k)
            lines.append(row(f"s/scene {k} (median)", sa and sa["median"], sb and sb["median"]))
        ma, mb = la.get("peak_memory"), lb.get("peak_memory")
        lines.append(row("peak memory MiB", ma and ma["bytes"] / 2**20, mb and mb["bytes"] / 2**20, 0))
    return "\n".join(lines)


def draw_recall_curve(report: dict, path: str | Path, size=(720, 440)) -> None:
    """Recall (y) at each visibility bin's centre (x), a line and dots per level; bins without
    GT are skipped; the GT count of each bin is printed above the x axis per level."""
    from PIL import Image, ImageDraw

    W, H = size
    left, right, top, bottom = 60, 150, 40, 62 + 12 * len(report["levels"])
    img = Image.new("RGB", (W, H), "white")
    d = ImageDraw.Draw(img)
    sx = lambda v: left + (W - left - right) * v  # noqa: E731
    sy = lambda v: H - bottom - (H - top - bottom) * min(max(v, 0.0), 1.0)  # noqa: E731
    d.rectangle([left, top, W - right, H - bottom], outline=(0, 0, 0))
    for k in range(11):
        y, x = sy(k / 10), sx(k / 10)
        d.line([left, y, W - right, y], fill=(232, 232, 232))
        d.text((left - 30, y - 6), f"{k / 10:.1f}", fill=(0, 0, 0))
        d.text((x - 8, H - bottom + 6), f"{k / 10:.1f}", fill=(0, 0, 0))
    d.text((left + 150, H - 18), "visible fraction of the GT in the reference view (bins of 0.1)", fill=(0, 0, 0))
    levels = level_items(report)
    threshold = levels[0][1]["recall_by_visibility"]["threshold"] if levels else 0.2
    c = report["checkpoint"]
    d.text((left, 8), f"recall at MSSD < {threshold:g} x diameter, suite {report['suite']['version']}, step "
                      f"{c['global_step']} ({c['representation']} {c['voxel_size'] * 1e3:g} mm, {len(c['parts'])} parts)",
           fill=(0, 0, 0))
    d.text((left, 22), f"device: {report['device']}", fill=(90, 90, 90))
    for n, (name, lv) in enumerate(levels):
        colour = LEVEL_COLOURS.get(name, (120, 120, 120))
        r = lv["recall_by_visibility"]
        edges = r["bin_edges"]
        pts = [(sx(0.5 * (edges[k] + edges[k + 1])), sy(v)) for k, v in enumerate(r["recall"]) if v is not None]
        if len(pts) > 1:
            d.line(pts, fill=colour, width=2)
        for x, y in pts:
            d.ellipse([x - 3, y - 3, x + 3, y + 3], fill=colour)
        for k, count in enumerate(r["num_gt"]):
            d.text((sx(0.5 * (edges[k] + edges[k + 1])) - 8, H - bottom + 22 + 12 * n), str(count), fill=colour)
        ly = top + 18 * n
        d.line([W - right + 10, ly + 6, W - right + 30, ly + 6], fill=colour, width=3)
        d.text((W - right + 34, ly), f"{name} AP {_f(lv.get('AP'))}", fill=(0, 0, 0))
    d.text((W - right + 10, H - bottom + 22), "GT per bin", fill=(90, 90, 90))
    buf = io.BytesIO()
    img.save(buf, format="PNG")
    atomic_write_bytes(path, buf.getvalue(), make_parents=True)
