"""Whole-scene SDT-6D latency, broken down as the paper reports it: fusion, network forward,
decoding (votes -> DBSCAN -> per-cluster aggregation) and ICP, for TSDF and point-cloud input.

Scenes (sdt6d_warp.data.synth.SceneGenerator, all eight procedural parts, 20-35 in the bin):
  ipd        IPD-sized: the reference camera 2064x1544 (IPD's photoneo) and three 3840x2160
  synthetic  the generator's default training rig: 4 cameras of 640x512
Stages, each timed alone on its device with synchronisation (torch.cuda.synchronize and
wp.synchronize_device), the median over --reps runs after --warmup:
  fusion   model.inputs.SceneFuser.fuse (TSDF or point cloud, plus the voxel-averaged scene points
           ICP refines against) and batch_scenes (voxelisation, features): what Predictor.detect
           runs before the network
  forward  SDT6D.forward in eval mode (no grad; bf16 autocast on CUDA with --precision bf16)
  decode   model.decode.aggregate_votes: voxels of I' with p_obj > vote_tau vote, DBSCAN, class,
           translation and chordal rotation mean per cluster
  icp      model.decode.refine: one batched ICP for every detection of the scene
The model is an untrained SDT6D at the default ModelConfig (8 classes) unless --checkpoint names
one. An untrained RoI head keeps (nearly) every coarse voxel and its objectness head votes at
random, so the voxel counts after each stage are printed (N input voxels, coarse kept of coarse,
|I| lifted, K = |I'|, votes, detections) and a trained network's times will differ. Where the
network detects nothing, ICP is timed on one detection per GT object instead (its GT pose moved
5 mm and 5 degrees; marked "(GT seeds)"), the work a trained network hands it.

Anchor: the paper's figures (RTX 5090, IPD at 2 mm; reported, not run here), fusion / forward /
post-processing (= decode + ICP): TSDF 1.37 / 0.78 / 1.94 s, PC 1.18 / 0.72 / 1.82 s.

  python benchmarks/bench_pipeline.py --device cuda:0
  python benchmarks/bench_pipeline.py --device cpu --scenes synthetic --image-scale 0.5 --voxel 0.004 --reps 1
"""
from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch
import warp as wp

from sdt6d_warp.data.parts import PartLibrary
from sdt6d_warp.data.synth import CameraRig, SceneGenerator
from sdt6d_warp.model.config import DecodeConfig, ModelConfig
from sdt6d_warp.model.decode import Detections, aggregate_votes, refine
from sdt6d_warp.model.inputs import SceneFuser, batch_scenes
from sdt6d_warp.model.objects import ObjectSet
from sdt6d_warp.model.sdt6d import SDT6D
from _common import device_name  # noqa: E402

PAPER_S = {"tsdf": (1.37, 0.78, 1.94), "pc": (1.18, 0.72, 1.82)}  # fusion, forward, post-processing
RIGS = {"ipd": [(2064, 1544)] + [(3840, 2160)] * 3, "synthetic": [(640, 512)] * 4}


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        wp.synchronize_device(str(device))
        torch.cuda.synchronize(device)


def timed(fn, device, reps: int, warmup: int):
    """(median seconds, the last result) of fn() after `warmup` untimed calls."""
    result = None
    for _ in range(warmup):
        result = fn()
    times = []
    for _ in range(reps):
        sync(device)
        t0 = time.perf_counter()
        result = fn()
        sync(device)
        times.append(time.perf_counter() - t0)
    return statistics.median(times), result


def gt_seeds(sample, objects: ObjectSet, device, seed: int = 0) -> Detections:
    """One detection per GT object: its pose rotated 5 degrees about a random axis, moved 5 mm."""
    rng = np.random.default_rng(seed)
    poses = np.array(sample.poses_m2w, np.float64)
    for P in poses:
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
        a = np.radians(5.0)
        P[:3, :3] = (np.eye(3) + np.sin(a) * K + (1 - np.cos(a)) * K @ K) @ P[:3, :3]
        d = rng.normal(size=3)
        P[:3, 3] += 0.005 * d / np.linalg.norm(d)
    classes = torch.as_tensor(objects.class_of(sample.obj_ids), device=device)
    n = len(classes)
    p = torch.as_tensor(poses, dtype=torch.float32, device=device)
    return Detections(torch.zeros(n, dtype=torch.long, device=device), classes,
                      torch.as_tensor(sample.obj_ids, device=device), torch.ones(n, device=device), p, p.clone())


def load_models(args, device):
    """({representation: (SDT6D in eval mode, DecodeConfig)}, PartLibrary, ObjectSet): a
    checkpoint's model (its config sets the input, the voxel size and the parts), or untrained
    ones at the default ModelConfig for every representation asked for."""
    if args.checkpoint is None:
        lib = PartLibrary()
        models = {r: (SDT6D(ModelConfig(representation=r, voxel_size=args.voxel, num_classes=len(lib))), DecodeConfig())
                  for r in args.representations.split(",")}
        return {r: (m.to(device).eval(), d) for r, (m, d) in models.items()}, lib, ObjectSet.from_part_library(lib)
    from sdt6d_warp.train.checkpoint import load_model

    model, config, _step = load_model(args.checkpoint, device)
    if config.data.source != "synthetic":
        raise SystemExit(f"{args.checkpoint}: trained on {config.data.source!r} data; the benchmark generates its "
                         "scenes from the parts of a synthetic config")
    args.voxel = config.model.voxel_size
    lib = PartLibrary(config.data.parts)
    objects = ObjectSet.from_part_library(lib, config.targets.model_points, config.targets.rot_points)
    return {config.model.representation: (model.eval(), config.decode)}, lib, objects


def run_scene(name, sample, models, objects, args, device):
    sizes = sample.image_sizes
    pixels = sum(w * h for w, h in sizes)
    rig = " + ".join(f"{sizes.count(s)}x{s[0]}x{s[1]}" for s in dict.fromkeys(sizes))
    print(f"\nscene {name}: {rig} ({pixels / 1e6:.1f} M pixels), {sample.num_objects} parts, "
          f"voxel {args.voxel * 1e3:g} mm")
    head = (f"{'input':>5} {'N':>8} {'coarse':>13} {'|I|':>8} {'K':>6} {'votes':>6} {'det':>4} | {'fusion':>7} "
            f"{'forward':>7} {'decode':>7} {'icp':>7} {'post':>7} {'total':>7} s | paper {'fusion':>6} "
            f"{'fwd':>5} {'post':>5} {'total':>5} s")
    print(head)
    print("-" * len(head))
    for representation, (model, decode_cfg) in models.items():
        m = model.config
        fuser = SceneFuser(representation, m.voxel_size, device, m.tsdf_max_abs_phi)

        def fuse():
            f = fuser.fuse_sample(sample)
            return f, batch_scenes([f], m)

        t_fuse, (fused, x) = timed(fuse, device, args.reps, args.warmup)
        autocast = dict(device_type=device.type, dtype=torch.bfloat16,
                        enabled=device.type == "cuda" and args.precision == "bf16")

        def forward():
            with torch.no_grad(), torch.autocast(**autocast):
                return model(x)

        t_fwd, out = timed(forward, device, args.reps, args.warmup)
        with torch.no_grad():
            t_dec, det = timed(lambda: aggregate_votes(x, out, objects, decode_cfg), device, args.reps, args.warmup)
            seeds = det if len(det) else gt_seeds(sample, objects, device)
            t_icp, _ = timed(lambda: refine(seeds, [fused.icp_points], objects, decode_cfg), device, args.reps,
                             args.warmup)
        votes = int((out.obj_prob[out.selected] > decode_cfg.vote_tau).sum())
        coarse = f"{int(out.roi.keep.sum())}/{len(out.roi.keep)}"
        det_text = f"{len(det):>4}" if len(det) else f"{len(seeds):>3}*"
        post = t_dec + t_icp
        pf, pw, pp = PAPER_S[representation]
        print(f"{representation:>5} {len(x):>8} {coarse:>13} {len(out.lifted_index):>8} {len(out.selected):>6} "
              f"{votes:>6} {det_text} | {t_fuse:7.3f} {t_fwd:7.3f} {t_dec:7.3f} {t_icp:7.3f} {post:7.3f} "
              f"{t_fuse + t_fwd + post:7.3f}   |       {pf:6.2f} {pw:5.2f} {pp:5.2f} {pf + pw + pp:5.2f}")
        del out, x, fused
        if device.type == "cuda":
            torch.cuda.empty_cache()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cpu", help="cpu or cuda:N")
    ap.add_argument("--scenes", default="ipd,synthetic", help="comma-separated: ipd, synthetic")
    ap.add_argument("--representations", default="tsdf,pc")
    ap.add_argument("--voxel", type=float, default=0.002, help="voxel size in metres (default 0.002)")
    ap.add_argument("--image-scale", type=float, default=1.0, help="scale every image size (a quick small run)")
    ap.add_argument("--objects", type=int, default=None, help="parts in the bin (default: the generator's 20-35)")
    ap.add_argument("--checkpoint", default=None,
                    help="a trained model of a synthetic config (its config sets the input, voxel size and parts)")
    ap.add_argument("--precision", default="fp32", choices=["fp32", "bf16"], help="forward precision on CUDA")
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--warmup", type=int, default=1)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--cpu-threads", type=int, default=1, help="torch threads on the CPU (default 1)")
    args = ap.parse_args()
    device = torch.device(args.device)
    if device.type == "cpu":
        torch.set_num_threads(args.cpu_threads)
    torch.manual_seed(args.seed)
    models, lib, objects = load_models(args, device)
    objects = objects.to(device)
    print(f"device: {device_name(str(device))}; torch {torch.__version__}, warp {wp.__version__}"
          + (f", {args.cpu_threads} torch thread(s)" if device.type == "cpu" else f", forward {args.precision}"))
    print(f"model: {args.checkpoint or 'untrained SDT6D, default ModelConfig (the RoI head keeps everything)'}; "
          "times are medians of", args.reps, "runs; columns: voxel counts after each stage, then seconds;"
          " det* = no detection, ICP timed on GT seeds")
    gen_device = str(device) if device.type == "cuda" else "cpu"
    for name in args.scenes.split(","):
        sizes = [(max(16, round(w * args.image_scale)), max(16, round(h * args.image_scale))) for w, h in RIGS[name]]
        gen = SceneGenerator(library=lib, rig=CameraRig(num_cameras=len(sizes), image_sizes=tuple(sizes)),
                             num_objects=args.objects if args.objects else (20, 35), device=gen_device)
        sample = gen.generate(seed=args.seed).sample
        run_scene(name, sample, models, objects, args, device)
    print("\npaper: SDT-6D on an RTX 5090, IPD scenes at 2 mm (reported, not run here); post = decode + ICP")


if __name__ == "__main__":
    main()
