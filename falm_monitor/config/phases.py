"""Amplitude floors by guidance phase: the one rule that reads ``phase_floors``.

A vehicle's nominal error is not one distribution over a flight: a lander's
braking burn tracks within a few metres, its terminal descent after the high
gate within tens. One amplitude floor for the whole flight is set by the worst
phase and leaves the quiet ones blind to an offset several times their own
nominal error. ``phase_floors`` gives phases their own floor (and so their own
divergence limit, ``divergence_factor`` times it):

    phase_floors: "braking=8.4, terminal=18.9"

A phase is named by the text of the phase topic's std_msgs/String messages; a
phase not listed, and the time before the first phase message, use
``amplitude_floor``. ``falm calibrate --phase-floors`` proposes them.
"""

from __future__ import annotations

import math

from .params import ConfigError, shown

#: a parameter value lists at most this many phases (a guidance mode table is short)
MAX_PHASES = 64


def phase_floors(text: str) -> dict[str, float]:
    """Return ``{phase name: floor}`` of a ``phase_floors`` value ('' gives {}).

    Entries ``name=floor`` separated by commas; names unique and without ``=`` or
    ``,``; floors finite numbers > 0.

    Raises:
        ConfigError: one line naming the entry and the form expected.
    """
    out: dict[str, float] = {}
    if not text.strip():
        return out
    entries = text.split(",")
    if len(entries) > MAX_PHASES:
        raise ConfigError(f"parameter 'phase_floors': {len(entries)} phases; at most "
                          f"{MAX_PHASES}")
    for entry in entries:
        name, sep, value = entry.partition("=")
        name = name.strip()
        if not sep or not name or "=" in value:
            raise ConfigError(f"parameter 'phase_floors': {shown(entry.strip())} is not "
                              "'phase=floor' (e.g. 'braking=8.4, terminal=18.9')")
        try:
            floor = float(value)
        except ValueError:
            floor = math.nan
        if not (math.isfinite(floor) and floor > 0):
            raise ConfigError(f"parameter 'phase_floors': phase {shown(name)} has floor "
                              f"{shown(value.strip())}; give a finite number > 0")
        if name in out:
            raise ConfigError(f"parameter 'phase_floors': phase {shown(name)} is given twice")
        out[name] = floor
    return out


def floor_text(floors: dict[str, float]) -> str:
    """Return the ``phase_floors`` value of ``{name: floor}`` (the inverse of the parser)."""
    return ", ".join(f"{name}={floor:g}" for name, floor in floors.items())
