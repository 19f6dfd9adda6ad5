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

A name that ``phase_floors`` can hold (:func:`name_problem`) is 1 to
:data:`MAX_NAME` printable characters (no control character: no newline, NUL or
ESC), neither ``=`` nor ``,``, and no blank at either end: exactly the text a phase
message must carry for the floor to apply. A phase a log names otherwise keeps
``amplitude_floor``: calibrate says so and never writes the name.
"""

from __future__ import annotations

import math

from .params import ConfigError, shown

#: a parameter value lists at most this many phases (a guidance mode table is short)
MAX_PHASES = 64
#: the longest phase name ``phase_floors`` holds
MAX_NAME = 64


def name_problem(name: str) -> str | None:
    """Return why ``name`` cannot be a phase of ``phase_floors`` (None: it can).

    The grammar of the module docstring; the reason is one short phrase.
    """
    if not name:
        return "an empty name"
    if len(name) > MAX_NAME:
        return f"longer than {MAX_NAME} characters"
    if not name.isprintable():
        return "a control or unprintable character"
    if "=" in name or "," in name:
        return "'=' or ','"
    if name != name.strip():
        return "a blank at an end (no phase message of the text as written could match)"
    return None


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
        why = name_problem(name)
        if why is not None:
            raise ConfigError(f"parameter 'phase_floors': phase {shown(name)} has {why}; a "
                              "phase name is printable text without '=' or ','")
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
    """Return the ``phase_floors`` value of ``{name: floor}`` (the inverse of the parser).

    Raises:
        ConfigError: a name outside the grammar (:func:`name_problem`).
    """
    for name in floors:
        why = name_problem(name)
        if why is not None:
            raise ConfigError(f"parameter 'phase_floors': phase {shown(name)} has {why}")
    return ", ".join(f"{name}={floor:g}" for name, floor in floors.items())
