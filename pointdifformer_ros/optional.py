"""Optional dependencies, checked before the work that needs them, with the command that installs them."""
from __future__ import annotations

import importlib

from pointdifformer_ros.errors import UserError

# import name -> pip name
PACKAGES = {"small_gicp": "small_gicp", "kiss_icp": "kiss-icp", "genz_icp": "genz-icp", "matplotlib": "matplotlib"}


def require(module: str, purpose: str) -> None:
    """UserError naming ``purpose`` and the install command unless ``module`` imports."""
    try:
        importlib.import_module(module)
    except ImportError as exc:
        pip_name = PACKAGES.get(module, module)
        raise UserError(f"{purpose} needs the Python package {pip_name!r}, which cannot be imported "
                        f"({type(exc).__name__}: {exc}); install it with: pip install {pip_name}") from None
