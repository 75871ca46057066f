"""Hydra's search path for depthbench (Hydra finds SearchPathPlugins only under ``hydra_plugins``): after the
package's ``conf/``, the studies of ``sweeps/`` and a user's ``./conf`` and ``./sweeps`` (depthbench.config_roots).
Other Hydra apps in the same environment are left alone."""
from hydra.core.config_search_path import ConfigSearchPath
from hydra.plugins.search_path_plugin import SearchPathPlugin

from depthbench.config_roots import extra_roots, is_depthbench_root


class DepthbenchSearchPath(SearchPathPlugin):
    def manipulate_search_path(self, search_path: ConfigSearchPath) -> None:
        if any(e.provider == "main" and is_depthbench_root(e.path) for e in search_path.get_path()):
            for root in extra_roots():
                search_path.append("depthbench", f"file://{root}")
