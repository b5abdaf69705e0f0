"""navsim_gmf.features."""
