"""Workflows: the jobs and commands that chain stages, above every stage package.

- :mod:`~tunnelsid.workflows.demo`: ``run_demo(out_dir)``, the whole main job
  (``tunnelsid demo``);
- :mod:`~tunnelsid.workflows.regeneration`: ``regenerate(...)``, re-reduce, re-model and
  rebuild many campaigns on dask (``tunnelsid regenerate``);
- :mod:`~tunnelsid.workflows.fit_cli`: ``tunnelsid fit`` (``--add s1`` diagnoses and refits);
- :mod:`~tunnelsid.workflows.diagnose_cli`: ``tunnelsid diagnose`` (``--html`` writes the
  report, ``--add`` refits);
- :mod:`~tunnelsid.workflows.indicial_cli`: ``tunnelsid indicial`` (``--figure`` draws the
  loops with the report's figures, ``--frequency-domain`` cross-checks the model);
- :mod:`~tunnelsid.workflows.calibrate_cli`: ``tunnelsid calibrate`` (the balance
  calibration and its report).

Workflows import stages; no stage imports a workflow (``tests/test_structure.py``).
"""
