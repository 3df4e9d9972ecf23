"""Built-in object specs (one YAML file per object), read by :mod:`eval.sim.catalog`."""
