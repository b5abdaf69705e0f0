"""Hydra config package (pkg://navsim_gmf.configs): the ``agent`` group."""
