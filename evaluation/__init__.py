"""Every harness that puts the parts together: the product (``onboard``, ``groundstation``) flown in the
simulator (``sim``).

Only this package and ``tests/`` may import ``sim`` together with ``onboard`` or ``groundstation``
(import-linter contracts in ``pyproject.toml``; ``docs/architecture.md``).

- :mod:`evaluation.evaluate` — ``sewerdrone evaluate``: Monte Carlo of whole missions (lockstep, or
  against an external autopilot).
- :mod:`evaluation.descent_montecarlo` — the descent alone in randomized shafts.
- :mod:`evaluation.faults` — fault scenarios injected into a lockstep run.
- :mod:`evaluation.soak` — ``sewerdrone bench soak``.
- ``bench_*`` — ``sewerdrone bench <name>`` (sim, detection, descent, latency, replay).
- :mod:`evaluation.synth_images`, :mod:`evaluation.synth_logs` — test scenes of painted markings (the
  simulator renders them) with their exact truth, and synthesized logs.
- :mod:`evaluation.scenes`, :mod:`evaluation.metrics`, :mod:`evaluation.plots` — the randomized shafts (their
  geometry the simulator's), the shared clearance / contact / safe-zone metrics, and the plots.
"""
