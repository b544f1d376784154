"""`sdt6d demo`, run small and in-process: every output is written (no temporary files left), the
results parse, the scores hold AP, the picture has its panels in colour, the fused PLY's scene
points lie on the generated scene; the stand-in it trains reloads as a checkpoint; the picture's
correct / wrong matching follows MSSD with symmetries."""
import json

import numpy as np
import pytest

from sdt6d_warp.commands import main

OUTPUTS = ("results.csv", "scores.json", "overlay.png", "fused.ply")
SMALL = ["--scenes", "2", "--image-size", "128", "104", "--fallback-config", "tiny.yaml", "--no-progress"]


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory):
    """One fallback run on the CPU (tiny.yaml trained a few seconds, as an install without the
    shipped checkpoint does), shared by the checks."""
    import io
    from contextlib import redirect_stdout

    out = tmp_path_factory.mktemp("demo") / "out"
    buf = io.StringIO()
    with redirect_stdout(buf):
        rc = main(["demo", "--out", str(out), "--device", "cpu", "--stand-in", "--train-seconds", "4", *SMALL])
    return rc, out, buf.getvalue()


def test_demo_with_the_shipped_checkpoint_detects_objects(tmp_path, capsys):
    # the package's own checkpoint (cpu-eight.yaml, trained on a CPU): real detections on held-out
    # scenes of its rig, not a stand-in
    from importlib.resources import files

    assert files("sdt6d_warp").joinpath("pretrained", "demo.pt").is_file()
    out = tmp_path / "out"
    assert main(["demo", "--out", str(out), "--device", "cpu", "--scenes", "3", "--no-progress"]) == 0
    printed = capsys.readouterr().out
    assert "STAND-IN" not in printed and "demo.pt" in printed
    scores = json.loads((out / "scores.json").read_text())
    assert scores["AP"] > 0.3, scores["AP"]


def test_demo_writes_every_output(demo_run):
    from sdt6d_warp.metrics.results_io import read_bop_results

    rc, out, printed = demo_run
    assert rc == 0
    assert "stand-in" in printed and "STAND-IN" in printed  # the fallback says what it is
    for word in ("AP", "AP25", "AP25mm", "Metrics", "MSSD", "times:", "AP_MSSD", "AP_MSPD"):
        assert word in printed
    # the per-object table names every part of tiny.yaml, and every bin of the typical level holds all three
    table = printed[printed.index("Object"):]
    for row in ("1 angle_bracket", "4 hex_nut", "5 spur_gear"):
        assert row in table
    for name in OUTPUTS + ("fallback_model.pt",):
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    assert not [p for p in out.rglob("*") if p.name.startswith(".")]  # no temporary files left behind
    assert (out / "dataset" / "test" / "000001").is_dir()

    estimates = read_bop_results(out / "results.csv")
    assert {e.scene_id for e in estimates} <= {0, 1}
    assert {e.obj_id for e in estimates} <= {1, 4, 5}  # tiny.yaml's parts
    for e in estimates:
        np.testing.assert_allclose(e.R @ e.R.T, np.eye(3), atol=1e-4)
    scores = json.loads((out / "scores.json").read_text())
    for key in ("AP", "AP25", "AP25mm"):
        assert isinstance(scores[key], float) and 0.0 <= scores[key] <= 1.0
    assert set(scores["per_object"]) <= {"1", "4", "5"} and scores["demo"]["scenes"] == 2


def test_demo_overlay_has_two_panels_in_colour(demo_run):
    from PIL import Image

    _, out, _ = demo_run
    with Image.open(out / "overlay.png") as im:
        assert im.width >= 1200 and im.height >= 400
        rgb = np.asarray(im.convert("RGB")).astype(int)
    r, g, b = rgb[..., 0], rgb[..., 1], rgb[..., 2]
    red = (r > 150) & (g < 120) & (b < 120)
    green = (g > 150) & (r < 140) & (b < 150)
    right = np.zeros_like(red)
    right[:, rgb.shape[1] // 2:] = True
    assert ((red | green) & right).sum() > 50  # every GT is drawn, found (green) or missed (red)
    grey = (np.abs(r - g) < 6) & (np.abs(g - b) < 6) & (r > 60)
    assert grey.mean() > 0.12  # the shaded depth behind (the bin, under its 15-25 coloured parts and labels)


def test_demo_fused_ply_lies_on_the_scene(demo_run):
    trimesh = pytest.importorskip("trimesh")
    from scipy.spatial import cKDTree

    from sdt6d_warp.data.bop import BopDataset
    from sdt6d_warp.data.pile import BinSpec

    _, out, _ = demo_run
    cloud = trimesh.load(out / "fused.ply")
    raw = cloud.metadata["_ply_raw"]["vertex"]["data"]
    points = np.asarray(cloud.vertices)
    scene = raw["instance"] == -1
    assert scene.sum() > 1000
    for k in range(int(raw["instance"].max()) + 1):
        assert len(np.unique(raw["obj_id"][raw["instance"] == k])) == 1

    # the scene the generator built: the parts at their GT poses in the bin (default BinSpec)
    sample = BopDataset(out / "dataset", "test")[0]  # the demo shows scene 0
    dataset = BopDataset(out / "dataset", "test")
    meshes = [BinSpec().mesh()]
    for obj, pose in zip(sample.obj_ids, sample.poses_m2w):
        v, f = dataset.model(int(obj))
        meshes.append((v @ pose[:3, :3].T + pose[:3, 3], f))
    mesh = trimesh.util.concatenate([trimesh.Trimesh(v, f, process=False) for v, f in meshes])
    samples, _ = trimesh.sample.sample_surface_even(mesh, 400_000, seed=0)
    dist, _ = cKDTree(samples).query(points[scene])
    # 4 mm voxel means of noisy depth; the surface samples' spacing (about 1 mm) adds to it
    assert np.median(dist) < 0.0015
    assert (dist < 0.004).mean() > 0.95


def test_stand_in_reloads_as_a_checkpoint(demo_run, tmp_path, device, capsys):
    _, out, _ = demo_run
    again = tmp_path / "again"
    rc = main(["demo", "--out", str(again), "--device", device, "--checkpoint", str(out / "fallback_model.pt"), *SMALL])
    assert rc == 0
    printed = capsys.readouterr().out
    assert "checkpoint fallback_model.pt" in printed and "STAND-IN" not in printed
    for name in OUTPUTS:
        assert (again / name).is_file()
    assert not (again / "fallback_model.pt").exists()


def test_demo_refuses_bad_arguments_in_one_line(tmp_path, capsys):
    assert main(["demo", "--out", str(tmp_path / "o"), "--checkpoint", str(tmp_path / "none.pt")]) == 2
    assert main(["demo", "--out", str(tmp_path / "o"), "--scenes", "0"]) == 2
    assert main(["demo", "--out", str(tmp_path / "o"), "--scenes", "2", "--show", "2"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 3 and all(line.startswith("sdt6d demo: ") for line in err)


def test_match_estimates_uses_mssd_with_symmetries():
    from sdt6d_warp.data.parts import PartLibrary
    from sdt6d_warp.data.symmetry import rotation_about_axis
    from sdt6d_warp.metrics.sample_eval import eval_models_of_parts
    from sdt6d_warp.overlay import match_estimates

    lib = PartLibrary(["hex_nut", "spur_gear"])
    models = eval_models_of_parts(lib.parts)
    nut, gear = (p.obj_id for p in lib.parts)
    d = models[nut].diameter
    gt = np.tile(np.eye(4), (2, 1, 1))
    gt[1, :3, 3] = [0.1, 0.0, 0.0]
    turned = np.eye(4)
    turned[:3, :3] = rotation_about_axis(np.pi / 3, [0, 0, 1])  # the nut's six-fold symmetry: no error
    shifted = np.eye(4)
    shifted[:3, 3] = [0.3 * d, 0, 0]  # 0.3 diameters off: wrong at 0.2
    near = gt[1].copy()
    near[:3, 3] += [0.05 * d, 0, 0]
    est = np.stack([shifted, turned, near, gt[1]])
    m = match_estimates([nut, nut, nut, gear], [0.9, 0.8, 0.7, 0.6], est, [nut, nut], gt, models, threshold=0.2)
    # by score, as BOP matches at one threshold: the shifted nut is nearest GT 0 but wrong, so GT 0
    # stays free; the turned nut finds it; the near one finds GT 1; the gear has no GT of its kind
    np.testing.assert_array_equal(m.correct, [False, True, True, False])
    assert m.error[0] == pytest.approx(0.3, rel=1e-6) and m.error[2] == pytest.approx(0.05, rel=1e-6)
    assert m.error[1] == pytest.approx(0.0, abs=1e-9) and np.isinf(m.error[3])
    np.testing.assert_array_equal(m.found, [True, True])
    np.testing.assert_array_equal(m.found_by, [1, 2])


def test_overlay_draws_correct_green_and_wrong_red():
    from sdt6d_warp.data.parts import PartLibrary
    from sdt6d_warp.data.pile import surface_samples
    from sdt6d_warp.data.synth import CameraRig, SceneGenerator
    from sdt6d_warp.metrics.sample_eval import eval_models_of_parts
    from sdt6d_warp.overlay import GREEN, RED, Drawn, match_estimates, overlay_image

    lib = PartLibrary(["hex_nut", "spur_gear"])
    gen = SceneGenerator(library=lib, rig=CameraRig(num_cameras=2, image_sizes=((160, 128),)), num_objects=4)
    s = gen.generate(seed=2).sample
    models = eval_models_of_parts(lib.parts)
    rng = np.random.default_rng(0)
    points = {p.obj_id: surface_samples(p.vertices, p.faces, 3000, rng) for p in lib.parts}
    est = s.poses_m2w.copy()
    est[3, :3, 3] += [0.5 * models[int(s.obj_ids[3])].diameter, 0, 0]  # the last one misplaced
    m = match_estimates(s.obj_ids, [0.9, 0.8, 0.7, 0.6], est, s.obj_ids, s.poses_m2w, models)
    np.testing.assert_array_equal(m.correct, [True, True, True, False])
    np.testing.assert_array_equal(m.found, [True, True, True, False])

    colour = lambda ok: GREEN if ok else RED  # noqa: E731
    ests = [Drawn(points[int(o)], p, colour(c), f"{o}") for o, p, c in zip(s.obj_ids, est, m.correct)]
    gts = [Drawn(points[int(o)], p, colour(f), f"{o}") for o, p, f in zip(s.obj_ids, s.poses_m2w, m.found)]
    ref = s.reference_view
    im = overlay_image(s.depths[ref], s.Ks[ref], s.T_w2c[ref], ests, gts, ["title"], ["estimates", "GT"], ["legend"],
                       panel_width=400)
    rgb = np.asarray(im).astype(int)
    assert rgb.shape[1] == 2 * 400 + 10 + 2 * 10
    left, right = rgb[:, :410], rgb[:, 410:]
    for half in (left, right):  # three found in green, the fourth in red: outlines at full colour
        assert (np.abs(half - GREEN).sum(-1) == 0).sum() > 3 * (np.abs(half - RED).sum(-1) == 0).sum() > 0


def test_labels_are_moved_apart_where_they_would_overlap():
    from sdt6d_warp.overlay import place_labels

    sizes = [(60, 14)] * 4
    corners = place_labels([(100, 100)] * 3 + [(300, 100)], sizes, (640, 400))
    boxes = [(x, y, x + w, y + h) for (x, y), (w, h) in zip(corners, sizes)]
    for i in range(4):
        for j in range(i):
            a, b = boxes[i], boxes[j]
            assert not (a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]), (i, j)
    assert corners[3] == (270, 100 - 14 - 2)  # alone: centred just above its anchor
    assert all(0 <= x <= 640 - 60 and 0 <= y <= 400 - 14 for x, y in corners)
    assert place_labels([(5, 3)], [(60, 14)], (640, 400)) == [(0, 0)]  # kept inside the panel


def test_scene_builders_live_in_the_data_package():
    # the benchmarks and tests take the bin scene and cameras from sdt6d_warp.data.bin_scene,
    # never from the demo command
    import ast
    from pathlib import Path

    root = Path(__file__).resolve().parent.parent
    for path in [*root.glob("benchmarks/*.py"), *root.glob("tests/*.py")]:
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom):
                assert node.module != "sdt6d_warp.demo", f"{path.name} imports from sdt6d_warp.demo"
            elif isinstance(node, ast.Import):
                assert all(a.name != "sdt6d_warp.demo" for a in node.names), f"{path.name} imports sdt6d_warp.demo"


def test_ring_cameras_look_at_the_bin():
    from sdt6d_warp.data.bin_scene import ring_cameras

    Ks, Ts = ring_cameras(5, 320, 240)
    target = np.array([0.0, 0.0, 0.03, 1.0])  # a point above the bin's floor centre
    for K, T in zip(Ks, Ts):
        np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-12)
        p = T @ target
        uv = (K @ p[:3])[:2] / p[2]
        assert p[2] > 0
        np.testing.assert_allclose(uv, [(320 - 1) / 2, (240 - 1) / 2], atol=1e-9)  # on the optical axis
