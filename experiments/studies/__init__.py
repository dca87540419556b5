"""The paper's studies (Section 5) and the transfer study, built on the hepn_jax trainer.

* :mod:`studies.plan`: budgets, seeds, the shared schedule; one ``RunSpec`` per Runner folder.
* :mod:`studies.execute`: train a RunSpec (skip finished, resume interrupted, lock, time, export).
* :mod:`studies.pipeline`: the priority queue of runs and evaluations that workers share.
* :mod:`studies.analysis`: converged/early returns, curves, CSV/markdown, bar and line charts.
* :mod:`studies.report`: main (Fig. 3), ablation (Table 1), sensitivity (Fig. 5), agents (Table 2).
* :mod:`studies.evaluate`, :mod:`studies.evalreport`: behaviour (Table 3), transfer, episode GIFs.
* :mod:`studies.paper`: the paper's published numbers, for side-by-side tables.

Entry point: ``experiments/reproduce.py`` (``make reproduce STUDY=...``).
"""
