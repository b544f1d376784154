"""Plain-text tables of evaluation scores, laid out as the SDT-6D paper's tables.

`bop_table` prints the IPD layout: one column per object id, rows MSPD, MSSD, MSSDmm (per-object
AP), then a line with AP, AP25 and AP25mm. `add_family_table` prints the MV-YCB layout: one row
per method or class with ADD-S AUC, ADD-(S) AUC, ADD-S < 2 and ADD-(S) < 2 (percent).
`object_table` prints the per-object layout of the paper's Table 2: one row per object with AP
(the mean of its MSSD and MSPD APs), AP_MSSD and AP_MSPD, then AP_MSSD_mm and the counted GT.
"""
from __future__ import annotations

import math
from typing import Mapping

__all__ = ["bop_table", "object_table", "add_family_table"]


def _fmt(v, digits: int) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "-"
    return f"{v:.{digits}f}"


def bop_table(scores: Mapping, digits: int = 3, include_excluded: bool = False) -> str:
    """The per-object AP table of `evaluate_bop24` scores (excluded objects left out by default)."""
    per_object = scores["per_object"]
    objs = [o for o in sorted(per_object, key=int) if include_excluded or not per_object[o].get("excluded")]
    width = max(digits + 3, max((len(str(o)) for o in objs), default=1))
    head = "Metrics".ljust(9) + " ".join(str(o).rjust(width) for o in objs)
    rows = [head, "-" * len(head)]
    for label, key in (("MSPD", "AP_MSPD"), ("MSSD", "AP_MSSD"), ("MSSDmm", "AP_MSSD_mm")):
        rows.append(label.ljust(9) + " ".join(_fmt(per_object[o].get(key), digits).rjust(width) for o in objs))
    rows.append("-" * len(head))
    rows.append(f"AP {_fmt(scores.get('AP'), digits)}   AP25 {_fmt(scores.get('AP25'), digits)}   "
                f"AP25mm {_fmt(scores.get('AP25mm'), digits)}")
    excluded = scores.get("excluded_obj_ids") or []
    if excluded:
        rows.append("excluded objects: " + ", ".join(str(o) for o in excluded))
    return "\n".join(rows)


def object_table(per_object: Mapping, names: Mapping | None = None, digits: int = 3) -> str:
    """One row per object of `evaluate_bop24`'s per_object (or rows that already hold "AP" and
    "name"), objects in id order; `names` {obj_id: name} labels the rows."""
    names = {str(k): v for k, v in (names or {}).items()}
    rows = []
    for obj in sorted(per_object, key=int):
        r = per_object[obj]
        ap = r.get("AP")
        if ap is None and r.get("AP_MSSD") is not None and r.get("AP_MSPD") is not None:
            ap = 0.5 * (r["AP_MSSD"] + r["AP_MSPD"])
        label = f"{obj} {r.get('name') or names.get(str(obj), '')}".strip()
        rows.append((label, ap, r.get("AP_MSSD"), r.get("AP_MSPD"), r.get("AP_MSSD_mm"), r.get("num_gt")))
    width = max([len("Object")] + [len(r[0]) for r in rows])
    cols = ("AP", "AP_MSSD", "AP_MSPD", "AP_MSSDmm", "GT")
    head = "Object".ljust(width) + "".join(c.rjust(11) for c in cols)
    out = [head, "-" * len(head)]
    for label, *values in rows:
        cells = [_fmt(v, digits).rjust(11) for v in values[:4]] + [str(values[4] if values[4] is not None else "-").rjust(11)]
        out.append(label.ljust(width) + "".join(cells))
    return "\n".join(out)


def add_family_table(rows: Mapping[str, Mapping], digits: int = 1) -> str:
    """rows: {name: scores with ADD-S_AUC, ADD(-S)_AUC, ADD-S_<2cm, ADD(-S)_<2cm} (e.g. per class and 'ALL')."""
    cols = (("ADD-S AUC", "ADD-S_AUC"), ("ADD-(S) AUC", "ADD(-S)_AUC"), ("ADD-S < 2", "ADD-S_<2cm"), ("ADD-(S) < 2", "ADD(-S)_<2cm"))
    name_w = max([len("Method")] + [len(str(n)) for n in rows])
    head = "Method".ljust(name_w) + " | " + " | ".join(c for c, _ in cols)
    out = [head, "-" * len(head)]
    for name, sc in rows.items():
        out.append(str(name).ljust(name_w) + " | " + " | ".join(_fmt(sc.get(k), digits).rjust(len(c)) for c, k in cols))
    return "\n".join(out)
