"""Checks of the algorithms' hyper-parameters, shared by DSAC and USDC."""

from __future__ import annotations

import numbers


def check_range(name: str, value: float, low: float, high: float, low_open: bool = False, high_open: bool = False) -> None:
    """
    Raise a ``ValueError`` naming the hyper-parameter if ``value`` is outside the given interval (NaN always is).

    :param name: the hyper-parameter's name, for the message
    :param value: its value
    :param low: lower bound
    :param high: upper bound
    :param low_open: exclude ``low``
    :param high_open: exclude ``high``
    """
    above_low = value > low if low_open else value >= low
    below_high = value < high if high_open else value <= high
    if not (above_low and below_high):  # written so that NaN fails both comparisons
        interval = f"{'(' if low_open else '['}{low}, {high}{')' if high_open else ']'}"
        raise ValueError(f"{name} must be in {interval}, got {value!r}")


def is_integer(value: object) -> bool:
    """Whether ``value`` is an integer (a Python or numpy one; not a float, not a bool)."""
    return isinstance(value, numbers.Integral) and not isinstance(value, bool)


def check_integer(name: str, value: int, low: int) -> None:
    """
    Raise a ``ValueError`` naming the hyper-parameter unless ``value`` is an integer (not a float or bool) ``>= low``.

    :param name: the hyper-parameter's name, for the message
    :param value: its value
    :param low: smallest allowed value
    """
    if not is_integer(value) or value < low:
        raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")
