"""The fleet's RK4 plant step compiled by numba, from the very equations a solo vehicle runs.

Over numpy arrays, a fleet's physics step is some 700 numpy calls whatever the
fleet's size, about 0.4 ms of call overhead a step before any arithmetic. With
numba (``pip install -e '.[fast]'``) the same :func:`vehicle.dynamics.plant_derivative`
(and :func:`~vehicle.dynamics.rotor_wrench`, which it calls) are compiled as
they are, and one loop over the vehicles integrates each with classical RK4,
like :func:`vehicle.dynamics.rk4_step`. No law is written twice: the loop's
source is generated from the state's and the parameters' field lists, and the
equations are the dynamics module's functions. numba keeps IEEE semantics
(no fast-math), so each vehicle's step is the solo step's, to the bit.

Without numba, :func:`make_kernel` returns None and the fleet steps over
arrays with numpy.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from vehicle.dynamics import PlantInputs, PlantParams, PlantState, plant_derivative, rotor_wrench

_SOURCE = '''
def kernel(S, V, W, PM, body_drag, h, out):
    h2 = 0.5 * h
    h6 = h / 6.0
    for i in range(S.shape[1]):
        s = ({state},)
        u = PlantInputs(V[0, i], V[1, i], V[2, i], V[3, i], W[0, i], W[1, i], W[2, i])
        P = PlantParams({params})
        k1 = derivative(s, u, P)
        k2 = derivative(({stage_k1},), u, P)
        k3 = derivative(({stage_k2},), u, P)
        k4 = derivative(({stage_k3},), u, P)
        for j in range({n}):
            out[j, i] = s[j] + h6 * (k1[j] + 2.0 * (k2[j] + k3[j]) + k4[j])
'''

_kernel: Callable | None = None
_tried = False


def _generate() -> str:
    """The kernel's source: the RK4 of rk4_step, spelled out for PlantState's fields."""
    n = len(PlantState._fields)
    params = ", ".join("body_drag" if name == "body_drag" else f"PM[{j}, i]"
                       for j, name in enumerate(PlantParams._fields))

    def stage(k: str, hh: str) -> str:
        return ", ".join(f"s[{j}] + {hh} * {k}[{j}]" for j in range(n))

    return _SOURCE.format(state=", ".join(f"S[{j}, i]" for j in range(n)), params=params,
                          stage_k1=stage("k1", "h2"), stage_k2=stage("k2", "h2"), stage_k3=stage("k3", "h"), n=n)


def make_kernel() -> Callable | None:
    """The compiled kernel, or None without numba. Compiled once per process."""
    global _kernel, _tried
    if _tried:
        return _kernel
    _tried = True
    try:
        from numba import njit
        from numba.extending import register_jitable
    except ImportError:
        return None
    register_jitable(rotor_wrench)          # returns the function itself: the solo path is untouched
    register_jitable(plant_derivative)
    namespace = {"PlantInputs": PlantInputs, "PlantParams": PlantParams, "derivative": plant_derivative}
    exec(compile(_generate(), "<fleet kernel>", "exec"), namespace)
    _kernel = njit(nogil=True)(namespace["kernel"])
    return _kernel


def param_matrix(params: PlantParams, n: int) -> np.ndarray:
    """The fleet's (stacked) parameters as one (fields, n) float array for the kernel."""
    rows = [np.broadcast_to(np.asarray(getattr(params, name), dtype=float), (n,))
            for name in PlantParams._fields]
    return np.ascontiguousarray(np.array(rows))
