"""The parts of the speed benchmarks (``benchmarks/classical_speed.py``, ``benchmarks/amdf_speed.py``,
``benchmarks/paired_speed.py``).

The entry scripts parse the options and run the phases; the parts are:

* ``../_timing.py``: the shared harness (machine, contention probes, op counts, best-of-N and
  interleaved timing, CUDA synchronisation, profiles, atomic writes); ``machine.py``: what each
  benchmark records about the machine and its software;
* ``systems.py``: the two classical test systems as numpy models (constant velocity, pendulum);
* ``filterpy_peers.py``: filterpy and pykalman looped over the batch, as in the textbook;
* ``dynamax_env.py``, ``dynamax_worker.py``, ``dynamax_peer.py``: dynamax in its own virtual
  environment (created by ``--create-dynamax-env``), the worker that runs inside it, and the
  rows made from its output;
* ``rows.py``, ``filterkit_rows.py``, ``classical_sections.py``, ``slow_paths.py``,
  ``float32_covariance.py``: the result rows, the filterkit variants and the sections of the
  classical run (batch, pendulum, one system, CUDA);
* ``classical_targets.py``, ``classical_tables.py``, ``classical_report.py``,
  ``report_format.py``, ``templates/performance.md``: the targets and the text of
  docs/performance.md;
* ``paired_report.py``: the statistics and table of ``benchmarks/paired_speed.py`` (its
  dynamax server is ``dynamax_env.DynamaxServer``);
* ``amdf_models.py``, ``amdf_phases.py``, ``amdf_profile.py``, ``amdf_report.py``,
  ``templates/performance-amdf.md``: the α-MDF speed benchmark and docs/performance-amdf.md.
"""
