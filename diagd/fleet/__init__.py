"""Fleet diagnosis: many vehicles' logs replayed on a Dask cluster, results as Parquet.

``diagd fleet`` (docs/fleet.md) runs one task per log. The layers inside, bottom up:
:mod:`~diagd.fleet.deps` (the optional packages and the one error class),
:mod:`~diagd.fleet.minutes` (per-minute residual statistics, a trace-like sink),
:mod:`~diagd.fleet.diagnose` (one log through the replay API: DTC events, counts, minutes),
:mod:`~diagd.fleet.sources` (logs, globs and URLs through fsspec; vehicle names; models),
:mod:`~diagd.fleet.task` (what a Dask worker runs for one log: fetch, hash, diagnose, rows),
:mod:`~diagd.fleet.store` (the Parquet datasets in RESULTS/, written so a run resumes),
:mod:`~diagd.fleet.runner` (the cluster, the task window, progress, Ctrl-C),
:mod:`~diagd.fleet.summary` (confirmed DTCs, top codes, drifting vehicles) and
:mod:`~diagd.fleet.plots` (``diagd fleet-report``'s figures).

Nothing here imports dask, pyarrow or fsspec at module level: ``import diagd.fleet`` works on
the base install, and :func:`diagd.fleet.deps.require` names the extra to install.
"""
