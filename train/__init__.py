"""Training, prediction and evaluation of SDT-6D (installed as sdt6d_warp.train).

  config.py      ExperimentConfig (model, targets, decode, data, train) from validated YAML
  data.py        datasets over generated and BOP scenes, augmentation, fusion and batching
  checkpoint.py  atomic checkpoints that resume exactly and load with weights_only=True
  loop.py        Trainer: warm-up and joint training, AMP, clipping, NaN stop, progress, TensorBoard
  predict.py     Predictor: checkpoint -> detections -> BOP results CSV (a partial file on a
                 failure), validation scores
  object_match.py  a checkpoint's objects against a dataset's (ids and models)
  __main__.py    python -m sdt6d_warp.train: `sdt6d train` (sdt6d_warp/commands/train.py)
  configs/       tiny, cpu-small, synthetic-2mm, ipd-2mm, ipd-1.25mm, mvycb-2mm
"""
