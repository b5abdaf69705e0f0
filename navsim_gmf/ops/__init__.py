"""navsim_gmf.ops."""
