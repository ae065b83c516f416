"""The study's orchestration, apart from training: what to run, where, and what it showed.

- `sweep`: grid specs, the ledger, population packing, the local and Ray backends, the worker.
- `schema`: the results schema every run writes (one row per agent and evaluation point).
- `report`: the study report (IQM, bootstrap intervals, marginals, metric links) from results.

Training itself (one population of agents) is `bitterwarp.trainer.loop`.
"""
