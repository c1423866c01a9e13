"""Thread limits for the registration's small linear algebra.

The products on registration's hot paths are small (tens of thousands of points times 3 or 6
parameters: the camera model's projections, the ECC Gauss-Newton normal equations). OpenBLAS
hands each of them to its thread pool, and on a busy 2-core station computer the hand-off costs
more CPU than the product: measured on the simulated snapshot station, the joint camera-model
refinement of 6 views took 0.37 s of CPU per view with OpenBLAS's default threads and 0.24 s on
one thread, same pose to 1e-12 (summation order). Registration therefore runs its BLAS calls on
one thread; the processing queue already runs captures in parallel worker processes.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any, TypeVar

from threadpoolctl import ThreadpoolController

F = TypeVar("F", bound=Callable[..., Any])

_controller: ThreadpoolController | None = None


def single_threaded_blas() -> Any:
    """A context manager that limits BLAS to one thread inside it (restored on exit)."""
    global _controller
    if _controller is None:
        _controller = ThreadpoolController()
    return _controller.limit(limits=1, user_api="blas")


def blas_single_thread(fn: F) -> F:
    """Decorator: run ``fn`` under :func:`single_threaded_blas`."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        with single_threaded_blas():
            return fn(*args, **kwargs)

    return wrapper  # type: ignore[return-value]
