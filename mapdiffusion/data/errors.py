"""The one error every reader raises on bad input: :class:`DataFormatError`, naming the file and
the field.

Readers catch what their parsers throw at the boundary (JSON, gzip, XML, pickle, Arrow, npz) and
what field access throws on a file of the wrong shape, and re-raise it as a
:class:`DataFormatError`, so callers handle one ``ValueError`` subclass and never see a
``KeyError`` or ``IndexError`` from inside a reader. Values a reader cannot use (NaN or infinite
coordinates at observed steps) raise it too, instead of passing on silently.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

FILE_FIELD = "<file>"
"""The field named when the file as a whole cannot be parsed (truncated, not JSON, not a zip ...)."""


class DataFormatError(ValueError):
    """A data file that cannot be read; the message is ``"<path>: field '<field>': <problem>"``.

    Args:
        path: the file (or, for in-memory input such as a prediction dict, a name for it).
        field: where in the file, e.g. ``"roads[3].geometry"``, ``"position_x"`` or
            :data:`FILE_FIELD`.
        problem: what is wrong, in words.

    Attributes:
        path: ``path`` as a :class:`~pathlib.Path`.
        field: ``field``.
        problem: ``problem``.
    """

    def __init__(self, path: str | Path, field: str, problem: str) -> None:
        self.path = Path(path)
        self.field = field
        self.problem = problem
        super().__init__(f"{path}: field {field!r}: {problem}")

    def __str__(self) -> str:  # KeyError, a base of MissingFieldError, would quote the message
        return str(self.args[0])

    def __reduce__(self) -> tuple:  # picklable, e.g. across DataLoader workers
        return (type(self), (self.path, self.field, self.problem))


class MissingFieldError(DataFormatError, KeyError):
    """A :class:`DataFormatError` for a key, column or array the file lacks; also a ``KeyError``."""


def describe(error: BaseException) -> str:
    """``"<ExceptionType>: <message>"``, for the problem text of a wrapped parser error."""
    text = str(error)
    return f"{type(error).__name__}: {text}" if text else type(error).__name__


def check_finite(values: np.ndarray, path: str | Path, field: str, where: np.ndarray | None = None) -> None:
    """Raise :class:`DataFormatError` if ``values`` (at ``where``, a broadcastable mask) holds NaN or inf.

    Raises:
        DataFormatError: naming ``field`` and the first bad index.
    """
    values = np.asarray(values)
    bad = ~np.isfinite(values)
    if where is not None:
        mask = np.asarray(where, dtype=bool)
        bad &= mask.reshape(mask.shape + (1,) * (bad.ndim - mask.ndim))
    if bad.any():
        first = tuple(int(i) for i in np.argwhere(bad)[0])
        at = "at valid steps " if where is not None else ""
        raise DataFormatError(
            path, field, f"has NaN or infinite values {at}({int(bad.sum())}, first at index {first})"
        )
