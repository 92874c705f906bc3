"""Offline experiments of the paper, runnable without ROS (numpy and matplotlib only).

* ``benchmark_2dof``: Section IV / Appendix II / Figs. 4-5, PD, classical SMC, FSMC and the
  ASMC stand-in on the Slotine-Li two-link arm, with and without the 100 sin(1.6 pi t)
  disturbance (``exo experiment benchmark-2dof --out DIR``).

Each experiment module has ``main(argv) -> int`` so the ``exo`` command can delegate to
it, and is also runnable as ``python -m exo_bringup.experiments.<name>``.
"""
