"""The 1 kHz messages as columns: decoded once into rows, turned into arrays once per flush.

The recorder decodes a State, Command or Telemetry payload with
:func:`~common.messages.decode_row` (validated exactly as ``decode_any`` validates, but no
message object and no array per field) and appends its row, one tuple, to the
:class:`RowBuffer` of its type. At a flush the buffer becomes a :class:`Block`: one array per
field, built in a few C-level calls (the rows transposed, each vector field's bytes joined
and viewed as an ``(n, k)`` float64 array), which the mapping slices into its batches.
"""

from __future__ import annotations

import typing
from collections.abc import Sequence

import numpy as np

from common.messages import (
    Bool,
    Float,
    Int,
    Joints,
    Message,
    Row,
    VarVec,
    Vec,
    row_fields,
    row_of,
)

ROW_TAGS = frozenset({"state", "command", "telemetry"})
"""The message types the recorder gathers as rows (1 kHz each); the others stay messages."""

_F8 = np.dtype("<f8")
JOINT_SPEC = typing.get_args(Joints)[1]
"""The spec of every joint vector (``common.messages.Joints``)."""


def _joint_columns(col: Sequence, n: int) -> np.ndarray:
    """(n, joints) of the joint vectors ``col`` (their bytes, or arrays); shorter ones padded
    with NaN."""
    rows = [np.frombuffer(b, dtype=_F8) if isinstance(b, bytes) else np.asarray(b, float)
            for b in col]  # fmt: skip
    widths = {r.size for r in rows}
    if len(widths) <= 1:
        return np.array(rows, dtype=float).reshape(n, widths.pop() if widths else 0)
    out = np.full((n, max(widths)), np.nan)
    for i, r in enumerate(rows):
        out[i, : r.size] = r
    return out


class Block:
    """The messages of one type as columns, in arrival order.

    ``block[name]``: ``(n,)`` int64 for an Int field, float64 for a Float, bool for a Bool,
    ``(n, k)`` float64 for a ``Vec(k)``, a tuple of n values for a Str (and any other field).
    The arrays may be read-only.
    """

    __slots__ = ("cls", "columns", "n")

    def __init__(self, cls: type[Message], columns: dict[str, object], n: int) -> None:
        self.cls = cls
        self.columns = columns
        self.n = n

    @property
    def tag(self) -> str:
        """The message type's tag."""
        return self.cls.TAG

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, name: str):
        return self.columns[name]

    def floats(self, name: str) -> np.ndarray:
        """A scalar field as float64 (booleans 0 / 1): what is logged of it."""
        return np.asarray(self.columns[name], dtype=np.float64)

    def take(self, rows: np.ndarray) -> Block:
        """The rows ``rows`` (a boolean mask or indexes) as a block of their own."""
        idx = np.flatnonzero(rows) if rows.dtype == bool else rows
        columns = {
            name: col[idx] if isinstance(col, np.ndarray) else tuple(col[i] for i in idx)
            for name, col in self.columns.items()
        }
        return Block(self.cls, columns, int(idx.size))

    @classmethod
    def of_rows(cls, msg_cls: type[Message], rows: Sequence[tuple]) -> Block:
        """The block of rows (``Row.values``) of one message class: a joint vector is a column
        per joint (an arm's rows have one length; rows of arms with fewer joints padded with
        NaN)."""
        n = len(rows)
        fields = row_fields(msg_cls)
        transposed = list(zip(*rows, strict=True)) if n else [() for _ in fields]
        columns: dict[str, object] = {}
        for (name, spec), col in zip(fields, transposed, strict=True):
            kind = type(spec)
            if kind is Vec:
                columns[name] = np.frombuffer(b"".join(col), dtype=_F8).reshape(n, spec.n)
            elif spec is JOINT_SPEC:  # one value per joint: a column per joint
                columns[name] = _joint_columns(col, n)
            elif kind is Float:
                columns[name] = np.array(col, dtype=np.float64)
            elif kind is Int:
                columns[name] = np.array(col, dtype=np.int64)
            elif kind is Bool:
                columns[name] = np.array(col, dtype=bool)
            else:  # Str, and rules without a column type of their own
                columns[name] = tuple(col)
        return cls(msg_cls, columns, n)

    @classmethod
    def of_messages(cls, msgs: Sequence[Message]) -> Block:
        """The block of message objects of one class (tests, the messages kept before the
        episode's start)."""
        return cls.of_rows(type(msgs[0]), [row_of(m).values for m in msgs])


class RowBuffer:
    """The rows of one message type waiting for the next flush."""

    __slots__ = ("cls", "rows")

    def __init__(self, cls: type[Message]) -> None:
        self.cls = cls
        self.rows: list[tuple] = []

    def __len__(self) -> int:
        return len(self.rows)

    def block(self) -> Block:
        """What it holds, as columns."""
        return Block.of_rows(self.cls, self.rows)


def as_block(msgs: Block | Sequence[Message]) -> Block:
    """A mapping's input as a block (mappings also take lists of messages, as before)."""
    return msgs if isinstance(msgs, Block) else Block.of_messages(msgs)


def message_of(row: Row) -> Message:
    """The message object of a row (validated again: only for the few messages that wait
    before an episode's start)."""
    fields = {
        name: np.frombuffer(value, dtype=_F8) if type(spec) in (Vec, VarVec) else value
        for (name, spec), value in zip(row_fields(row.cls), row.values, strict=True)
    }
    return row.cls(**fields)


def field_index(cls: type[Message], name: str) -> int:
    """Position of field ``name`` in the rows of ``cls``."""
    return [n for n, _ in row_fields(cls)].index(name)


__all__ = [
    "ROW_TAGS",
    "Block",
    "RowBuffer",
    "as_block",
    "field_index",
    "message_of",
]
