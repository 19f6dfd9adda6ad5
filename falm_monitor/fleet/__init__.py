"""Fleet replay: ``falm fleet`` over many logs, on local processes or a Dask cluster.

Layout: :mod:`.sources` (which logs, and their folder names), :mod:`.engine`
(one replay task per log, retries, lost workers; the local pool and Dask),
:mod:`.report` (fleet.csv / fleet.parquet, fleet.json, fleet.html) and
:mod:`.cli`. A worker runs exactly :func:`falm_monitor.replay.replay_log`.
"""
