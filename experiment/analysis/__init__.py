"""What runs show: reading an experiment directory (``load``), the curves' measures
(``measures``, ``stats``), paired tests (``paired``), the paper's claims (``claims``), the
student alone (``student``), the decision rules' simulated error rates (``simulate``), and one
run's curve read as ``train``'s closing lines (``holding``, ``headline``)."""
