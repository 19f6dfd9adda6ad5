"""The detection campaign: ``falm campaign`` (many seeded descents, detectors, ROC/AMOC).

Layout: :mod:`.runs` (the fault model's draws and the labels from truth),
:mod:`.evaluate` (a run through the pipeline, every detector at every
threshold), :mod:`.metrics` (detection, lead time and false alarms per
threshold; the curves and the matched-false-alarm table), :mod:`.report`
(campaign.json, runs.csv, figures, HTML) and :mod:`.cli`. The detectors are
:mod:`falm_monitor.campaign.detectors`.
"""
