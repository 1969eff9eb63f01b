"""Stage packages that are also the API functions of the same name.

``tunnelsid.design`` and ``tunnelsid.diagnose`` are subpackages and, in ``tunnelsid``, the
functions ``ts.design(spec)`` and ``ts.diagnose(data, model)``. Importing a subpackage rebinds
the attribute on ``tunnelsid`` to the module, which would shadow the function; a callable
module keeps ``ts.design(...)`` and ``ts.diagnose(...)`` working whichever was bound last.
"""

from __future__ import annotations

import sys
import types
from collections.abc import Callable
from typing import Any


def make_callable(module_name: str, func: Callable[..., Any]) -> None:
    """Calling the module ``module_name`` calls ``func`` with the same arguments."""

    class _CallableStage(types.ModuleType):
        __doc__ = sys.modules[module_name].__doc__

        def __call__(self, *args: Any, **kwargs: Any) -> Any:
            return func(*args, **kwargs)

    sys.modules[module_name].__class__ = _CallableStage
