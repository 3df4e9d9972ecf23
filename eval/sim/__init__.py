"""The visuo-tactile grasp simulator (issue 3).

A parallel gripper holds an object between a GelSight finger and a sponge finger; a camera at
the gripper centre looks at the object between the fingers. As in the paper's data collection
(Anzai & Takahashi 2020, Sec. IV-A) the object is fixed in the robot frame and the gripper moves,
so the object slides in the hand. Modules: ``catalog`` (object specs from YAML), ``textures``
(procedural visual and height textures), ``motion`` (pose-change profiles), ``geometry`` (sensor
calibration written to ``meta["sensor"]``), ``camera`` and ``tactile`` (renderers; ``taxim_backend`` the optional Taxim one), ``scene``
(one sequence), ``config`` (presets) and ``generate`` (datasets, workers, splits).
"""
