"""Multi-view bin-picking data: one sample type, readers of real datasets, a synthetic generator.

  sample.py   MultiViewSample: depth maps, intrinsics, world->camera extrinsics and GT poses of
              one (scene, image group), in metres; the one place BOP millimetres become metres
  bop.py      reader of BOP-format datasets (IPD's per-sensor files and plain single-sensor ones)
  mvycb.py    reader of the MV-YCB SymMovCam layout (not BOP), into the same sample type
  render.py   multi-view depth rendering by ray casting (Warp wp.Mesh), one launch for all views
  parts.py    procedural industrial parts with their true symmetries (BOP models_info)
  pile.py     parts dropped into an open bin and settled by ray-cast contact
  sensor.py   structured-light depth sensor model: noise, dropout, projector shadows, quantisation
  synth.py    the generator: in-memory samples, or a BOP dataset on disk the loader reads back
  bin_scene.py  the demo's simple bin of solids and its ring of cameras (demo, benchmarks, tests)

Units: metres inside; millimetres only at the BOP file boundary. Extrinsics are world->camera
(BOP cam_R_w2c); poses are model->world unless a name says otherwise. Camera axes are OpenCV's.
Modules are imported on use, so `import sdt6d_warp.data` is cheap.
"""
