"""This project's reproduction of DIAL's experiments (§4) on the embedded benchmark: the report driver's pieces
(:mod:`~dial_trl.reproduce.report`, :mod:`~dial_trl.reproduce.claims`, :mod:`~dial_trl.reproduce.suite`,
:mod:`~dial_trl.reproduce.ceiling`, :mod:`~dial_trl.reproduce.tasks`, :mod:`~dial_trl.reproduce.cache`,
:mod:`~dial_trl.reproduce.plots`, :mod:`~dial_trl.reproduce.run_metrics`), running many trainings
(:mod:`~dial_trl.reproduce.orchestration`), closed-loop driving in highway-env (not in DIAL;
:mod:`~dial_trl.reproduce.closed_loop`, :mod:`~dial_trl.reproduce.closed_loop_report`) and the speed benchmarks'
records (:mod:`~dial_trl.reproduce.benchmarking`, :mod:`~dial_trl.reproduce.flops`).

It may import the library and :mod:`dial_trl.runtime`; neither imports it (``tests/test_layering.py``).
"""
