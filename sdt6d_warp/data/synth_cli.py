"""`sdt6d synth`: write a synthetic multi-view bin-picking dataset in BOP layout.

  sdt6d synth --out DIR --scenes N --cameras C --seed S [--objects K | --objects MIN MAX]
              [--width W --height H] [--split train] [--device cpu|cuda]

Writes DIR/models (PLY in mm, models_info.json), DIR/<split>/<scene>/ with per-sensor files
(cam0 is the reference, overhead camera), DIR/synth_info.json and DIR/contact_sheet.png.
"""
from __future__ import annotations

import argparse
import time


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", required=True, help="output dataset folder")
    parser.add_argument("--scenes", type=int, default=10, help="number of scenes (default 10)")
    parser.add_argument("--cameras", type=int, default=5, help="cameras per scene, 3..13 (default 5)")
    parser.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    parser.add_argument("--objects", type=int, nargs="+", default=None, metavar="K",
                        help="parts per scene: K, or MIN MAX (default 20 35)")
    parser.add_argument("--width", type=int, default=640, help="image width (default 640)")
    parser.add_argument("--height", type=int, default=512, help="image height (default 512)")
    parser.add_argument("--split", default="train", help="split folder name (default train)")
    parser.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N (default cpu)")
    parser.add_argument("--no-contact-sheet", action="store_true", help="skip contact_sheet.png")


def run(args) -> int:
    from .synth import CameraRig, SceneGenerator, write_bop_dataset

    if not 3 <= args.cameras <= 13:
        raise SystemExit(f"sdt6d synth: --cameras must be in 3..13, got {args.cameras}")
    if args.scenes < 1:
        raise SystemExit(f"sdt6d synth: --scenes must be >= 1, got {args.scenes}")
    objects = (20, 35) if args.objects is None else args.objects
    if isinstance(objects, list) and len(objects) not in (1, 2):
        raise SystemExit("sdt6d synth: --objects takes K or MIN MAX")
    objects = objects[0] if isinstance(objects, list) and len(objects) == 1 else tuple(objects)
    rig = CameraRig(num_cameras=args.cameras, image_sizes=((args.width, args.height),))
    gen = SceneGenerator(rig=rig, num_objects=objects, device=args.device)
    t0 = time.perf_counter()
    samples = write_bop_dataset(gen, args.out, args.scenes, seed=args.seed, split=args.split,
                                contact_sheet=not args.no_contact_sheet)
    dt = time.perf_counter() - t0
    n_obj = sum(s.num_objects for s in samples)
    print(f"wrote {len(samples)} scenes x {args.cameras} cameras ({n_obj} parts) to {args.out} in {dt:.1f} s")
    return 0
