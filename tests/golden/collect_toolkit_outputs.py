"""Collects the BOP toolkit's outputs for the golden test into tests/data/bop_golden/:
bop_toolkit_errors.json (its per-estimate MSSD and MSPD errors, from the errors_*.json files
of eval_calc_errors.py) and bop_toolkit_scores_bop24.json (eval_bop24_pose.py's final scores).

    python tests/golden/collect_toolkit_outputs.py EVAL_DIR/sdt6dgolden_ipd-test OUT_DIR

Only figures are kept; the toolkit's code stays outside this repository (see tests/golden/README.md).
"""
import json
import shutil
import sys
from pathlib import Path


def collect(result_dir: Path, out: Path) -> None:
    errors = {}
    for kind in ("mssd", "mspd"):
        rows = []
        for path in sorted((result_dir / f"error={kind}_ntop=0").glob("errors_*.json")):
            for e in json.loads(path.read_text()):
                # one error per GT instance of the estimate's object (the toolkit's n_top=0 lists)
                rows.append({"scene_id": e["scene_id"], "im_id": e["im_id"], "obj_id": e["obj_id"], "score": e["score"],
                             "errors": {gt: vals[0] for gt, vals in sorted(e["errors"].items(), key=lambda kv: int(kv[0]))}})
        errors[kind] = rows
    (out / "bop_toolkit_errors.json").write_text(json.dumps(errors, indent=1))
    shutil.copyfile(result_dir / "scores_bop24.json", out / "bop_toolkit_scores_bop24.json")


if __name__ == "__main__":
    collect(Path(sys.argv[1]), Path(sys.argv[2]))
