# SPDX-License-Identifier: GPL-3.0-or-later
"""Records across stage and process boundaries, by field name.

A dataclass crosses a process boundary (a job file, a worker's result, a Dask task's return) as a dict of
its fields by name, and is rebuilt by name: reordering or adding a field can never swap two arrays, and a
name one side does not know is an error that names it, not a silent drop. ``fields_of`` and ``build`` are
the two halves; what a field's value becomes on the wire (an array in an .npz, a JSON value) is the
caller's.
"""
from __future__ import annotations

import dataclasses

__all__ = ["RecordError", "fields_of", "build"]


class RecordError(ValueError):
    """A record's fields do not match its class: the message names the class and the fields."""


def fields_of(obj) -> dict:
    """{name: value} of every field of the dataclass instance ``obj`` (values as they are, not copied)."""
    return {f.name: getattr(obj, f.name) for f in dataclasses.fields(obj)}


def build(cls, values: dict, *, where: str = ""):
    """``cls(**values)``, refusing names ``cls`` has no field for and required fields that are missing."""
    names = {f.name for f in dataclasses.fields(cls)}
    required = {f.name for f in dataclasses.fields(cls)
                if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING}
    unknown, missing = sorted(set(values) - names), sorted(required - set(values))
    if unknown or missing:
        at = f" ({where})" if where else ""
        raise RecordError(f"{cls.__name__}{at}: " + "; ".join(
            [f"unknown field(s) {', '.join(unknown)}"] * bool(unknown) +
            [f"missing field(s) {', '.join(missing)}"] * bool(missing)))
    return cls(**values)
