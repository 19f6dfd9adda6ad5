"""What a replay writes of its result: summary.json, JUnit XML, the diagnosis.

Each formats a :class:`~falm_monitor.core.result.RunResult`, which the core fills
(:mod:`falm_monitor.core.runstats`); the terminal table is :mod:`.terminal`.

The time base and the meaning of the figures: :mod:`falm_monitor.core.runstats`.
"""

from __future__ import annotations

import json
import re
from collections.abc import Sequence
from pathlib import Path
from xml.sax.saxutils import escape

from ...config import MonitorConfig
from ...core.conversion import FIELD_OF, UNSET
from ...core.result import RunResult
from .outputs import write_text_atomic

#: more than this share of samples compared with an extrapolated reference is said
EXTRAPOLATED_SHARE = 0.05


def _set(name: str, value: float) -> str:
    return f"--set {name}={value:.3g}"


def _rejections(reasons: dict) -> str:
    """Return the rejection counts, closed, with the hint their reasons call for.

    A component's name (its elements not finite, the rest of the message fine) hints
    at an uncontrolled axis; 'unset' (every compared element NaN together) is a
    source that set nothing, which leaving one component out would not fix.
    """
    text = ", ".join(f"{r}: {c}" for r, c in reasons.items()) + ")"
    if any(r in FIELD_OF or r == "quaternion" for r in reasons):
        text += "; NaN on an uncontrolled axis? leave that component out (--components)"
    if reasons.get(UNSET):
        text += "; unset: every compared field NaN, the source set nothing yet"
    return text


def diagnose(result: RunResult, config: MonitorConfig, ref_period: float | None) -> list[str]:
    """Return warnings: most states made no sample (the cause, the fix); many extrapolated."""
    n = result.n_state
    lost = {k: v for k, v in result.n_rejected.items() if v}
    total = sum(lost.values())
    out = []
    assoc = result.association or {}
    if result.time_jumps_back:
        out.append(f"the samples' stamps went back {result.time_jumps_back} time(s) (a log "
                   "recorded twice? split files that overlap?): alarm intervals are split at "
                   "each jump; replay the parts apart")
    samples = assoc.get("interpolated", 0) + assoc.get("extrapolated", 0)
    wait = assoc.get("wait_s", config.reference_wait_s)
    per = f"{ref_period:.3g} s" if ref_period else "irregularly"
    longer = max(2.0 * (ref_period or wait), wait + 0.5)
    # the wait in force is at most window_s (association.wait_of): a longer one needs both
    wait_fix = _set("reference_wait_s", longer) + (
        f" {_set('window_s', longer)}" if longer > config.estimator.window_s else "")
    if samples and assoc.get("extrapolated", 0) > EXTRAPOLATED_SHARE * samples:
        k = assoc["extrapolated"]
        out.append(f"{k} of {samples} samples ({100.0 * k / samples:.0f} %) used an "
                   f"extrapolated reference: none came within reference_wait_s = {wait:g} s "
                   f"after their stamps; {wait_fix} waits longer")
    if not n or total * 2 <= n:
        return out
    reason, k = max(lost.items(), key=lambda kv: kv[1])
    timeout = config.reference_timeout_s
    # a wait shorter than the reference's period decides states before the next one comes:
    # waiting (interpolation) is the fix, not a longer timeout (extrapolation)
    short_wait = bool(ref_period) and wait < ref_period and assoc.get("wait_expired", 0)
    fixes = {
        "stale_reference": (f"no reference came within reference_wait_s = {wait:g} s after "
                            f"them (period {per}): {wait_fix}"
                            if short_wait else
                            f"the reference was over reference_timeout_s = {timeout:g} s away "
                            f"(period {per}): "
                            f"{_set('reference_timeout_s', max(ref_period or 0, 2 * timeout))}"),
        "beyond_extrapolation": f"no reference came within reference_wait_s = {wait:g} s "
                                f"after them (period {per}): {wait_fix}",
        "no_reference": "there was no reference yet at their stamps (it starts later, or the "
                        "clocks differ: --list shows both ranges; --time-offset)",
        "invalid_reference": "the reference had just been rejected ("
                             + _rejections(result.rejected_reasons["reference"]),
        "bad_state": "the state messages were rejected ("
                     + _rejections(result.rejected_reasons["state"]),
        "duplicate_t": f"their stamps were closer than min_dt_s = "
                       f"{config.estimator.min_dt_s:g} to the previous one",
        "late_t": "they were stamped before the previous state (out of order, within "
                  f"late_tolerance_s = {config.estimator.late_tolerance_s:g})",
        "no_transform": "TF had no transform between the frames at their stamps "
                        f"(tf_tolerance_s = {config.tf_tolerance_s:g})",
        "frame_mismatch": "state and reference frames differ and nothing relates them",
        "absent_state": f"the TF messages did not hold child frame '{config.state_tf_child}'",
        "aligning": "they were used to fit the alignment",
    }
    out.append(f"{k} of {n} states had no usable sample because {fixes.get(reason, reason)}")
    return out


# -- the terminal ------------------------------------------------------------------
#: characters XML 1.0 cannot hold: controls but tab, newline, return; surrogates; FFFE/FFFF
_NOT_XML = re.compile("[\x00-\x08\x0b\x0c\x0e-\x1f\ud800-\udfff\ufffe\uffff]")


def write_summary(path: Path, result: RunResult) -> None:
    """Write ``result`` as summary.json.

    Byte-identical across runs: keys sorted, the wall time left out (JUnit has it).
    """
    write_text_atomic(path, json.dumps(result.to_json(), indent=2, sort_keys=True) + "\n")


def result_status(r: RunResult | None) -> str:
    """Return a log's status in a set: failed (no result), incomplete (a prefix), ok."""
    return "failed" if r is None else ("ok" if r.complete else "incomplete")


def worst_status(statuses: Sequence[str]) -> str:
    """Return the status of a set of logs: the worst of theirs."""
    return next((w for w in ("failed", "incomplete") if w in statuses), "ok")


def write_set_summary(path: Path, command: str,
                      entries: Sequence[tuple[str, str, RunResult | None, str | None]]) -> dict:
    """Write the top summary.json of a folder of several logs' results; return it.

    ``entries``: each log's (log, folder name, result or None when it failed, error).
    ``status`` is the worst of theirs (failed, incomplete, ok): the one rule of every
    folder a falm run of several logs writes (``falm replay`` of several, ``falm
    fleet``), so whatever replaces whatever, the top says which run wrote it and how
    it ended. Byte-identical across runs.
    """
    st = [result_status(r) for _, _, r, _ in entries]
    worst = worst_status(st)
    doc = {"command": command, "status": worst, "complete": worst == "ok",
           "n_logs": len(entries),
           "logs": [{"log": log, "folder": name, "status": x, "error": err,
                     "alarm": None if r is None else r.alarm}
                    for (log, name, r, err), x in zip(entries, st)]}
    write_text_atomic(path, json.dumps(doc, indent=2, sort_keys=True) + "\n")
    return doc


def write_junit(path: Path, results: Sequence[tuple[str, RunResult | None, str | None]]
                ) -> None:
    """JUnit XML: a test case per log; failure when alarmed; error when unusable or partial.

    ``time`` is the wall time of each replay; the log's duration is a property.
    """
    def q(text: str) -> str:
        # XML 1.0 has no way to write most control characters (a path may hold them,
        # and lone surrogates from undecodable names): written as \xNN, the file parses
        text = _NOT_XML.sub(lambda m: f"\\x{ord(m.group()):02x}" if ord(m.group()) < 256
                            else f"\\u{ord(m.group()):04x}", text)
        return escape(text, {'"': "&quot;", "\n": "&#10;", "\r": "&#13;", "\t": "&#9;"})

    fails = errors = 0
    cases = []
    for log, s, err in results:
        wall = (s.wall_time_s if s is not None else None) or 0.0
        lines = [f'  <testcase classname="falm.replay" name="{q(str(log))}" time="{wall:.3f}">']
        if s is not None:
            lines.append("    <properties>")
            for k in ("duration_s", "t_start", "n_samples", "n_valid"):
                lines.append(f'      <property name="{k}" value="{q(str(getattr(s, k)))}"/>')
            lines.append("    </properties>")
        if err is not None:
            errors += 1
            lines.append(f'    <error message="{q(err)}"/>')
        else:
            if not s.complete:
                errors += 1
                lines.append(f'    <error message="incomplete: '
                             f'{q(s.incomplete_reason or "")}"/>')
            if s.alarm:
                fails += 1
                msg = "; ".join(f"{a:.3f}-{b:.3f} s {c}"
                                for a, b, c in s.alarm_intervals_since_start)
                lines.append(f'    <failure message="transient-instability alarm (seconds since '
                             f't_start): {q(msg)}"/>')
        lines.append("  </testcase>")
        cases += lines
    head = (f'<?xml version="1.0" encoding="UTF-8"?>\n<testsuite name="falm replay" '
            f'tests="{len(results)}" failures="{fails}" errors="{errors}">')
    write_text_atomic(path, "\n".join([head, *cases, "</testsuite>\n"]))
