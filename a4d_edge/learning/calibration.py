"""The tables and axes of an update: a new axis's isotonic row, and the running bundle's rows carried over.

An update changes one axis (or appends it) and refits the tables of the axes it moved;
every other axis keeps its endpoints and its table row as the running bundle has them.
Isotonic rows are fitted by ``a4d_edge.calibrate.fit_tables`` on float32 λ, as the graph
applies them (``a4d_edge.method.calibrate``).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from a4d_edge.calibrate import fit_tables
from a4d_edge.errors import UserInputError
from a4d_edge.method import AxisSet, CalibrationTables, calibrate, project

F32 = np.float32


def table_row(tables: CalibrationTables, k: int) -> tuple[np.ndarray, np.ndarray]:
    """One axis's knots with the padding (repeats of the last knot) removed."""
    x, y = tables.x[k], tables.y[k]
    m = len(x)
    while m > 2 and x[m - 1] == x[m - 2] and y[m - 1] == y[m - 2]:
        m -= 1
    return x[:m].copy(), y[:m].copy()



def replace_axis(axes: AxisSet | None, row: AxisSet) -> AxisSet:
    """``axes`` with the rows of ``row`` replaced (same name) or appended (new name)."""
    if axes is None:
        return row
    if row.dim != axes.dim:
        raise UserInputError(f"new axis is {row.dim}-D, the bundle's are {axes.dim}-D")
    names, pos, neg = list(axes.names), axes.axis_pos.copy(), axes.axis_neg.copy()
    for i, n in enumerate(row.names):
        if n in names:
            k = names.index(n)
            pos[k], neg[k] = row.axis_pos[i], row.axis_neg[i]
        else:
            names.append(n)
            pos = np.vstack([pos, row.axis_pos[i:i + 1]])
            neg = np.vstack([neg, row.axis_neg[i:i + 1]])
    return AxisSet(tuple(names), pos, neg)


def replace_tables(names: Sequence[str], tables: CalibrationTables | None, tables_names: Sequence[str],
                   rows: Mapping[str, tuple[np.ndarray, np.ndarray]]) -> CalibrationTables:
    """Tables for ``names``: ``rows`` where given, else the row of ``tables`` (by name), else identity."""
    have = list(tables_names)
    knots = []
    for n in names:
        if n in rows:
            knots.append(rows[n])
        elif tables is not None and n in have:
            knots.append(table_row(tables, have.index(n)))
        else:
            knots.append((np.array([0.0, 1.0], F32), np.array([0.0, 1.0], F32)))
    return CalibrationTables.from_knots(knots)


def fit_row(lam: np.ndarray, y: np.ndarray, min_samples: int) -> tuple[np.ndarray, np.ndarray]:
    """One isotonic row fitted on float32 λ (``a4d_edge.calibrate.fit_tables``)."""
    t, _ = fit_tables(np.asarray(lam, F32)[:, None], np.asarray(y, F32)[:, None], np.ones((len(lam), 1), bool),
                      min_samples=min_samples)
    return table_row(t, 0)


def axis_eta(axes: AxisSet, tables: CalibrationTables, name: str, z: np.ndarray) -> np.ndarray:
    """η of one axis for embeddings ``z``, through the reference (``a4d_edge.method``)."""
    k = axes.names.index(name)
    return calibrate(project(z, axes), tables)[:, k]


def same_endpoints(a: AxisSet, b: AxisSet, name: str) -> bool:
    """Whether axis ``name`` has bit for bit the same endpoints in ``a`` and ``b``."""
    i, j = a.names.index(name), b.names.index(name)
    return bool(np.array_equal(a.axis_pos[i], b.axis_pos[j]) and np.array_equal(a.axis_neg[i], b.axis_neg[j]))
