"""A tiny math namespace, so one source of every law runs on one vehicle and on a batch.

The physics and the control laws take ``ns``: :data:`SCALAR` (plain Python
floats, ``math``; the fastest for one vehicle) or :data:`ARRAY` (numpy arrays,
one element per vehicle: structure of arrays). A value branch is written as
``ns.where(cond, a, b)`` and a limit as ``ns.clip`` / ``ns.minimum`` /
``ns.maximum``, which are a plain ``if`` on floats and elementwise selects on
arrays. Both arguments of ``where`` are evaluated, so a law guards its own
divisions (``ns.where(y != 0, y, 1)``) instead of relying on the branch.

For finite inputs the two give the same numbers: the operations are the same
IEEE ones, and the libm functions agree to the last bit or within an ulp.
"""

from __future__ import annotations

import math

import numpy as np


class Scalar:
    sin = staticmethod(math.sin)
    cos = staticmethod(math.cos)
    tan = staticmethod(math.tan)
    asin = staticmethod(math.asin)
    acos = staticmethod(math.acos)
    atan2 = staticmethod(math.atan2)
    sqrt = staticmethod(math.sqrt)
    hypot = staticmethod(math.hypot)
    isnan = staticmethod(math.isnan)

    @staticmethod
    def where(cond, a, b):
        return a if cond else b

    # the builtins are C: cheaper than a Python-level select, the same for finite numbers
    minimum = staticmethod(min)
    maximum = staticmethod(max)

    @staticmethod
    def clip(x, lo, hi):
        return lo if x < lo else (hi if x > hi else x)


class Array:
    sin = staticmethod(np.sin)
    cos = staticmethod(np.cos)
    tan = staticmethod(np.tan)
    asin = staticmethod(np.arcsin)
    acos = staticmethod(np.arccos)
    atan2 = staticmethod(np.arctan2)
    sqrt = staticmethod(np.sqrt)
    isnan = staticmethod(np.isnan)
    where = staticmethod(np.where)
    minimum = staticmethod(np.minimum)
    maximum = staticmethod(np.maximum)

    @staticmethod
    def hypot(a, b):
        # np.hypot guards against overflow at several times the cost; our values are
        # speeds and accelerations, far from it
        return np.sqrt(a * a + b * b)

    @staticmethod
    def clip(x, lo, hi):
        # np.clip's dispatch costs more than the two selects it performs
        return np.minimum(np.maximum(x, lo), hi)


SCALAR = Scalar()
ARRAY = Array()


def stack(records: list):
    """One record of arrays from records of floats (frozen dataclasses or NamedTuples of
    one type, nested ones included): field f of the result holds every record's f, in
    order. A field equal in every record stays a plain value (numpy broadcasts it, for
    less work)."""
    from dataclasses import fields, is_dataclass

    first = records[0]
    names = first._fields if isinstance(first, tuple) else [f.name for f in fields(first)]
    values = {}
    for name in names:
        column = [getattr(r, name) for r in records]
        if is_dataclass(column[0]) or (isinstance(column[0], tuple) and hasattr(column[0], "_fields")):
            values[name] = stack(column)
        elif all(c == column[0] for c in column):
            values[name] = column[0]
        else:
            values[name] = np.array(column, dtype=float)
    return type(first)(**values)
