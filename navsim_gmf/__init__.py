"""GMF-Drive: Gated Mamba Fusion with spatial-aware BEV representation, as a NAVSIM agent plugin."""

__version__ = "0.1.0"
