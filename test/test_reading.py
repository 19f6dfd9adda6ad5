"""What a person reads: one time base everywhere, JUnit time, help texts (issue 15)."""

from __future__ import annotations

import argparse
import json
import re
import xml.etree.ElementTree as ET

import numpy as np
import pytest

from falm_monitor.cli import _SUBCOMMANDS, build_parser, main
from falm_monitor.io.logs.simbags import OdometrySeries, write_odometry_bag


def diverging_bag(path):
    """A state that starts 3 s before its reference (its first samples have none) and
    diverges at 20 s: the log's start and the first sample differ."""
    rate, n = 50.0, 2500
    t = 1.7e9 + np.arange(n) / rate
    tau = t - t[0]
    pos = np.stack([10.0 * tau, np.zeros(n), np.full(n, 5.0)], axis=1)
    vel = np.tile([10.0, 0.0, 0.0], (n, 1))
    rng = np.random.default_rng(2)
    st = pos + 0.05 * rng.standard_normal((n, 3))
    st[:, 0] += np.where(tau > 20.0, 0.5 * np.exp(0.6 * np.maximum(tau - 20.0, 0.0)), 0.0)
    late = tau >= 3.0
    return write_odometry_bag(path, {
        "/s": OdometrySeries(t, st, vel),
        "/r": OdometrySeries(t[late], pos[late], vel[late])}, receive_delay_s=0.002)


def test_one_time_base_in_terminal_json_html_and_junit(tmp_path, capsys):
    bag = diverging_bag(tmp_path / "bag")
    out = tmp_path / "o"
    rc = main(["replay", str(bag), "--state-topic", "/s", "--reference-topic", "/r",
               "--components", "position", "--tolerance", "position=0.5", "--out", str(out),
               "--junit", str(tmp_path / "j.xml")])
    text = capsys.readouterr().out
    assert rc == 0
    s = json.loads((out / "summary.json").read_text())
    # t_start is the log's start: its first state message, not the first sample
    assert s["t_start"] == pytest.approx(1.7e9, abs=1e-6)
    assert s["first_sample_s"] == pytest.approx(3.0, abs=0.05)
    (a, b, cause), = s["alarm_intervals_since_start"]
    assert 20.0 < a < 30.0
    abs_a = s["alarm_intervals"][0][0]
    assert abs_a - s["t_start"] == pytest.approx(a, abs=1e-9)
    # the terminal: t_start printed once, the interval in seconds since it
    assert text.count(repr(s["t_start"])) == 1
    assert f"alarm {a:.3f} s .. {b:.3f} s" in text
    assert f"{abs_a:.3f}" not in text  # no epoch seconds
    # JUnit: the same seconds
    case = ET.parse(tmp_path / "j.xml").getroot().find("testcase")
    assert f"{a:.3f}-{b:.3f} s" in case.find("failure").get("message")
    # the HTML report and its figures: the same seconds
    assert main(["report", str(out), "--out", str(tmp_path / "rep")]) == 0
    page = (tmp_path / "rep" / "report.html").read_text()
    assert f"{a:.1f}&ndash;{b:.1f} s ({cause})" in page
    from falm_monitor.report import find_runs

    run, = find_runs([out])
    assert run.t_rel[0] == pytest.approx(s["first_sample_s"], abs=1e-9)
    capsys.readouterr()


def test_junit_time_is_the_wall_time_and_the_duration_a_property(tmp_path, capsys):
    bag = diverging_bag(tmp_path / "bag")
    out = tmp_path / "o"
    assert main(["replay", str(bag), "--state-topic", "/s", "--reference-topic", "/r",
                 "--components", "position", "--out", str(out), "--quiet",
                 "--junit", str(tmp_path / "j.xml")]) == 0
    s = json.loads((out / "summary.json").read_text())
    case = ET.parse(tmp_path / "j.xml").getroot().find("testcase")
    # the replay's wall time (kept out of summary.json, which is byte-identical across
    # reruns): well under the log's 47 s
    assert "wall_time_s" not in s
    assert 0.0 < float(case.get("time")) < 0.2 * s["duration_s"]
    props = {p.get("name"): p.get("value") for p in case.iter("property")}
    assert float(props["duration_s"]) == pytest.approx(s["duration_s"])
    capsys.readouterr()


@pytest.mark.parametrize("name", [n for n, _, _ in _SUBCOMMANDS])
def test_every_option_has_help_and_the_help_has_no_markup(name, capsys):
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    p = sub.choices[name]
    for action in p._actions:
        if isinstance(action, argparse._HelpAction):
            continue
        assert action.help and action.help is not argparse.SUPPRESS and len(action.help) > 8, \
            (name, action.dest)
    text = p.format_help()
    assert "``" not in text and "default: None" not in text and "default: False" not in text
    # an option that takes a file and has no value by default says what is used instead
    for action in p._actions:
        if action.dest == "config":
            assert re.search(r"default|without it", action.help), name


def test_chunk_tape_keeps_the_first_pass_and_raises_its_damage_after_it():
    """Damage met in the fit's pass ends it; the replay's pass gets the same chunks and
    then the same error, as a single pass would (the prefix replayed, exit 3)."""
    from types import SimpleNamespace

    from falm_monitor.io.logs import reading
    from falm_monitor.io.logs.source import BagReadError

    damage = BagReadError("damaged (CRC)")
    a, b = SimpleNamespace(n_read=5), SimpleNamespace(n_read=5)

    class Source:  # a pass over a log: two chunks, then the damage
        calls = 0

        def chunks(self):
            Source.calls += 1
            yield a
            yield b
            raise damage

    for keep, want_calls in ((None, 1), (0, 2)):
        Source.calls = 0
        tape = reading.ChunkTape(Source().chunks, keep=keep)
        got = list(tape.first())
        assert got == [a, b]
        again = []
        with pytest.raises(BagReadError) as err:
            for ch in tape.second():
                again.append(ch)
        assert again == [a, b] and err.value is damage
        assert Source.calls == want_calls and tape.rereads == want_calls - 1


def test_a_subcommand_imports_only_its_own_modules():
    """`falm replay` must not pay at every start for the campaign, the fleet's Dask or
    scipy.stats: only the chosen subcommand's module is imported."""
    import subprocess
    import sys

    code = ("import sys; from falm_monitor.cli import main\n"
            "try:\n    main(['replay', '--help'])\nexcept SystemExit:\n    pass\n"
            "print(sorted(m for m in sys.modules if m.startswith(('falm_monitor.campaign', "
            "'falm_monitor.fleet', 'falm_monitor.calibrate', 'scipy.stats', 'dask'))))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout
    assert out.strip().splitlines()[-1] == "[]"
    # and the full parser (every subcommand) still builds for the help of each
    assert set(build_parser()._subparsers._group_actions[0].choices) == {
        n for n, _, _ in _SUBCOMMANDS}
