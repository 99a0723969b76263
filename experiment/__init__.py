"""On top of the game and the learner: run configs and profiles, run directories, experiments."""
