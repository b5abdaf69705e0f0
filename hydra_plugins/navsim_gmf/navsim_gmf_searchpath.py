"""Hydra SearchPathPlugin: makes ``agent=gmf_drive`` (and every ablation yaml) resolvable inside
NAVSIM's unmodified scripts, with no copying and no extra flag.

Hydra discovers plugins by scanning the ``hydra_plugins`` namespace package, so this file only has
to be installed; ``hydra_plugins/`` deliberately has no ``__init__.py``.
"""

from hydra.core.config_search_path import ConfigSearchPath
from hydra.plugins.search_path_plugin import SearchPathPlugin

# ``navsim_gmf/configs`` holds the ``agent/`` config group, mirroring NAVSIM's ``common/agent``.
GMF_CONFIG_SEARCH_PATH = "pkg://navsim_gmf.configs"
PROVIDER = "navsim-gmf"


class NavsimGMFSearchPathPlugin(SearchPathPlugin):
    """Appends navsim-gmf's config package to every Hydra app's search path."""

    def manipulate_search_path(self, search_path: ConfigSearchPath) -> None:
        search_path.append(provider=PROVIDER, path=GMF_CONFIG_SEARCH_PATH)
