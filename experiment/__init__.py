"""On top of the game and the learner: the paper's experiment, in four rooms and its commands.

Bottom up, each room imports only the rooms before it (``tests/test_layers.py`` holds this):

* ``experiment.design``: the paper's constants, run configs and profiles, experiment spec
  files (``experiment/specs/``), the plan of an experiment's runs;
* ``experiment.runs``: starting and watching a run's processes, playing episodes (evaluation,
  the evaluator, levels, videos), running many runs (here or on Ray);
* ``experiment.analysis``: reading an experiment directory (or one run's curve) and deciding
  what it shows: measures, paired tests, the claims, the student alone, their error rates;
* ``experiment.report``: the figures and tables, REPORT.md and metrics.json;
* the top: the commands (``commands``, ``tools``, ``watch``, their ``options``), the
  experiment as a whole (``experiment``) and the Python API (``api``).
"""
