"""The old-setup studies (paper Section 5 and beyond), built on the hepn_jax trainer.

* :mod:`studies.plan`: every study's runs, budgets and seeds, as data; one ``RunSpec`` per run.
* :mod:`studies.execute`: train the runs (skip finished, resume interrupted, park checkpoints).
* :mod:`studies.evaluate`: deterministic evaluation of exported actors and reference policies.
* :mod:`studies.report`: every table and figure, and the old-setup part of RESULTS.md.
* :mod:`studies.paper`: the paper's published numbers, for side-by-side tables.

Entry point: ``experiments/reproduce.py`` (``make reproduce STUDY=...``).
"""
