"""navsim_gmf.model."""
