"""The study's orchestration, apart from training: what to run, where, and what it showed.

- `sweep`: grid specs, the ledger, population packing, the local and Ray backends, the worker.
- `report`: the study report (IQM, bootstrap intervals, marginals, metric links) from results.
- `curves`: learning curves per task and config group, with the seed band (part of the report).

Training itself (one population of agents) is `bitterwarp.trainer.loop`; the results schema that
every run writes, train or sweep, is `bitterwarp.trainer.results_schema`.
"""
