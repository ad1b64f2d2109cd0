"""Start-up hook that lets rl-zoo3 train sb3-dfbt's algorithms (``--algo dfbt_sac`` / ``bpql`` / ``adrl``).

rl-zoo3 has no plugin entry point and builds its ``--algo`` choices from
``rl_zoo3.utils.ALGOS`` before it imports ``--gym-packages``. So ``sb3_dfbt_zoo.pth``
(installed beside this module) calls :func:`install` at interpreter start. That only puts
a finder on ``sys.meta_path``: nothing else is imported, no torch, and nothing happens unless
a program imports rl-zoo3. When one of the modules below has executed, the function of
``sb3_dfbt.zoo`` named beside it adds sb3-dfbt's entries to it.

Set ``SB3_DFBT_ZOO=0`` in the environment to switch the hook off.
"""

import os
import sys

_HOOKS = {
    "rl_zoo3.utils": "register_algos",
    "rl_zoo3.hyperparams_opt": "register_samplers",
    "rl_zoo3.exp_manager": "patch_experiment_manager",
}


class _RegisteringLoader:
    """Runs the real loader, then the registration; everything else is the real loader's."""

    def __init__(self, loader, hook: str) -> None:
        self._loader = loader
        self._hook = hook

    def create_module(self, spec):
        return self._loader.create_module(spec)

    def exec_module(self, module) -> None:
        self._loader.exec_module(module)
        try:
            import importlib

            getattr(importlib.import_module("sb3_dfbt.zoo"), self._hook)(module)
        except Exception as err:  # never break rl-zoo3 for algorithms that are not ours
            import warnings

            warnings.warn(
                f"sb3-dfbt could not register with {module.__name__} ({err!r}); --algo dfbt_sac/bpql/adrl are unavailable",
                stacklevel=2,
            )

    def __getattr__(self, name: str):
        return getattr(self._loader, name)


class ZooFinder:
    """A meta-path finder that finds nothing itself: it wraps the loader of the rl-zoo3 modules above."""

    def find_spec(self, name: str, path=None, target=None):
        hook = _HOOKS.get(name)
        if hook is None:
            return None
        for finder in sys.meta_path:
            if finder is self or not hasattr(finder, "find_spec"):
                continue
            spec = finder.find_spec(name, path, target)
            if spec is not None:
                break
        else:
            return None
        if spec.loader is not None and hasattr(spec.loader, "exec_module"):
            spec.loader = _RegisteringLoader(spec.loader, hook)
        return spec


def install() -> None:
    if os.environ.get("SB3_DFBT_ZOO", "1") == "0":
        return
    if not any(type(f).__name__ == "ZooFinder" for f in sys.meta_path):
        sys.meta_path.insert(0, ZooFinder())
