"""navsim_gmf.model.planner."""
