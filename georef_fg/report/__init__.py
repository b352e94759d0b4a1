"""Figures (thesis Fig. 5.12-5.18), point clouds and the self-contained HTML report of a results directory.

Entry points: ``georef_fg.report.html.build_report(results_dir) -> Path`` (what `georef-fg run` and
`georef-fg report` call); ``georef_fg.report.clouds.write_estimator_clouds(...)`` for a caller that holds the
epochs and poses in memory; the plotting functions in ``georef_fg.report.figures`` take plain arrays.
"""
