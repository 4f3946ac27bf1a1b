"""Results and reports: what a result is measured on (:mod:`~flockrl.app.results.protocol`), a
run's final test and its ``results.json`` (:mod:`~flockrl.app.results.final_test`), its plots, the
experiment trackers (:mod:`~flockrl.app.results.loggers`), the sweep report (flockrl-report,
:mod:`~flockrl.app.results.report`) and the paper's experiments (flockrl-reproduce). This module
imports nothing: the torch-free ones among them (protocol, loggers) stay torch-free.
"""
