"""Monte Carlo and sensitivity studies: study files (config), the runner behind concurrent.futures.Executor
(process pool, Dask LocalCluster or a Dask scheduler), and the outputs (study.json/csv, aggregates, figures).

Entry points: ``georef_fg.studies.runner.run_study(study_toml, out_dir, executor)`` and
``run_study_from_cli`` (`georef-fg study`).
"""
