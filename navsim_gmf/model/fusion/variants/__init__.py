"""The built-in fusion variants, one module each; importing this package registers them all."""

from navsim_gmf.model.fusion.variants import (  # noqa: F401 - imported for their registration
    c_effimamba,
    ca,
    ca_effimamba,
    gmf,
    hca_bevssm,
    hca_effimamba,
    sa,
)
