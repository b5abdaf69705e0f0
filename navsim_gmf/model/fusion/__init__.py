"""navsim_gmf.model.fusion: the fusion stages between the camera and LiDAR branches.

``registry.py``: the stage contract's factory (``build_fusion_stage``), ``FusionConfig`` and the open
variant registry; ``variants/``: one module per built-in variant; the other modules are the
components the variants are made of (channel attention, gated cross-attention, BEV-SSM, AwareSSM,
polar positional encoding, HCA, EfficientVMamba, TransFuser's GPT) and the gated-fusion skeleton.
Import what you need from its module.
"""
