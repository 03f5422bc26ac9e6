"""Errors raised by the core, and the one range check every parameter goes through.

The errors subclass built-ins so callers can catch broadly.
"""

import math
from collections.abc import Iterator
from contextlib import contextmanager
from numbers import Integral
from typing import Any


class ParameterError(ValueError):
    """A physical parameter is missing, non-finite or outside its allowed range.

    The message names the field and the allowed range, so it can be shown to a person.
    """

    def __init__(self, field: str, message: str):
        super().__init__(f"{field}: {message}")
        self.field = field
        self.reason = message


class ParameterErrors(ValueError):
    """Several parameters of one request are wrong: each is a :class:`ParameterError`,
    so a form can flag every field at once rather than one per attempt."""

    def __init__(self, errors: list[ParameterError]):
        super().__init__("; ".join(str(error) for error in errors))
        self.errors = list(errors)


class Collector:
    """Gathers the ParameterErrors of several checks; :meth:`done` raises them together.

    ``with collector.check(): ...`` runs one check and keeps its error instead of raising.
    """

    def __init__(self) -> None:
        self.errors: list[ParameterError] = []

    @contextmanager
    def check(self) -> Iterator[None]:
        try:
            yield
        except ParameterErrors as several:
            self.errors.extend(several.errors)
        except ParameterError as error:
            self.errors.append(error)

    def add(self, field: str, message: str) -> None:
        """Keep a finding of the caller's own (a check that is not a function)."""
        self.errors.append(ParameterError(field, message))

    def done(self) -> None:
        if len(self.errors) == 1:
            raise self.errors[0]
        if self.errors:
            raise ParameterErrors(self.errors)


def check_number(
    field: str,
    value: Any,
    low: float = -math.inf,
    high: float = math.inf,
    unit: str = "",
    *,
    open_low: bool = False,
    open_high: bool = False,
    why: str = "",
) -> float:
    """``value`` as a float if it is a finite real number in the interval (``[low, high]``,
    open at an end with ``open_low`` / ``open_high``), else ParameterError saying what is
    allowed (and ``why``, appended). A bool is refused: True as a mass is a caller's
    mistake, not 1 kg."""
    allowed = f"a finite number{_bounds(low, high, open_low, open_high)} {unit}".rstrip()
    number = math.nan
    if isinstance(value, int | float) and not isinstance(value, bool):
        try:
            number = float(value)
        except OverflowError:  # an integer beyond any float: out of every range
            number = math.nan
    inside = (low < number if open_low else low <= number) and (
        number < high if open_high else number <= high
    )
    if not (math.isfinite(number) and inside):
        raise ParameterError(field, f"must be {allowed}, got {value!r}{why}")
    return number


def _bounds(low: float, high: float, open_low: bool, open_high: bool) -> str:
    """ " in [lo, hi]", " > lo", " <= hi" or nothing: the bounds a person needs to read."""
    if math.isinf(high) and math.isinf(low):
        return ""
    if math.isinf(high):
        return f" {'>' if open_low else '>='} {low:g}"
    if math.isinf(low):
        return f" {'<' if open_high else '<='} {high:g}"
    return f" in {'(' if open_low else '['}{low:g}, {high:g}{')' if open_high else ']'}"


def check_int(field: str, value: Any, low: int, high: int | None = None) -> int:
    """``value`` as an int in ``[low, high]`` (``high=None``: no upper bound), bools
    refused, else ParameterError saying what is allowed."""
    allowed = f"an integer >= {low}" if high is None else f"an integer from {low} to {high}"
    if isinstance(value, bool) or not isinstance(value, Integral):
        raise ParameterError(field, f"must be {allowed}, got {value!r}")
    number = int(value)
    if number < low or (high is not None and number > high):
        raise ParameterError(field, f"must be {allowed}, got {number}")
    return number


class GaitFileError(ValueError):
    """A motion file cannot be read; the message names the line or column at fault."""
