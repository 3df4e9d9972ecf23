"""The paper's experiments and the tracking comparison (issue 7).

``base`` (predictions, predictors, the corrupted-condition loop), ``paper`` (Table I, Table II,
gate under noise, gate per object, the paper's findings), ``learning`` (learning curves from
training runs), ``tracking`` (trackers over measurement sources, ATE/RPE/NEES, the null
tracker), ``tracker_adapters`` (``fusion.trackers`` back-ends as track functions),
``dgml_predictor`` (checkpoints as predictors), ``dgml_source`` (the memoised
predictor), ``components`` (finds checkpoints, estimators and trackers at run time),
``plots`` (figures) and ``runner`` (``run_evaluation``: everything into one results directory).
"""
