"""The SDT-6D network (paper Sec. 3.3-3.6): staged heatmaps, dual-window sparse transformer, voting pose head.

Modules, in the order a scene flows through them:
  config.py     ModelConfig: every hyperparameter, validated, from/to YAML
  blocks.py     residual submanifold blocks (norm, activation)
  attention.py  dual-window sparse transformer block (window self-attention, SphereFormer style)
"""
