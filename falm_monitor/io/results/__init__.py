"""Results out: a run's folder and what is written in it.

* :mod:`.outputs` (the run folder, committed as a set; indicators.csv through
  :mod:`.csvwriter`'s child process), :mod:`.outbag` (the output topics as mcap);
* :mod:`.summary` (summary.json, JUnit, the diagnosis of a run), :mod:`.terminal`
  (the terminal table and ranking).
"""
