"""The paper's constants, defined once (Liu and Jin, sections 3.2 and 5, Table 1).

The experiment (``experiment/design/plan.py``) scales its frame counts from these and the
report (``experiment/analysis/measures.py``, ``experiment/analysis/claims.py``) reads its curves
and claims against them; nothing else spells them.
"""

from __future__ import annotations

import tomllib

from experiment.design.spec import SPECS
from game.world import N_ACTIONS

ACTIONS = N_ACTIONS  # the seven (v, ω) actions of Table 1
# The transfer configurations are the paper's spec file's (experiment/specs/paper.toml): β0,
# the probability of the transfer branch at frame 0; the transfer action is one of the expert's
# top TOP_K actions; T_tran of the four ε_T-greedy configurations [frames], keyed by the tag of
# their names ("transfer_150k" -> "150k").
_TRANSFER = [c for c in tomllib.loads((SPECS / "paper.toml").read_text(encoding="utf-8"))
             ["configurations"] if c["kind"] == "transfer"]
TRANSFER_BELIEF = float(_TRANSFER[0]["transfer_belief"])  # 0.9
TOP_K = int(_TRANSFER[0]["top_k"])  # 3
TRANSFER_PERIODS = {c["name"].removeprefix("transfer_"): int(c["transfer_period"])
                    for c in _TRANSFER}  # 150k, 300k, 700k, 1M
assert all(c["transfer_belief"] == TRANSFER_BELIEF and c["top_k"] == TOP_K for c in _TRANSFER)
EPSILON_START, EPSILON_FINAL = 1.0, 0.1  # ε-greedy, annealed linearly ...
ANNEAL = 1_000_000  # ... over this many frames
EPISODES = 50_000  # a run's length in the paper [episodes]
BUDGET = 4_300_000  # [frames] those 50,000 episodes at the paper's ~87 frames an episode
CURVE_BLOCK = 100  # [episodes] the paper's curves average blocks of 100 episodes ...
CURVE_POINTS = EPISODES // CURVE_BLOCK  # ... so a curve has 500 points ...
SMOOTHING = 0.9  # ... smoothed exponentially with this factor (a window of ~2% of the run)
# Claims 1 and 2 (section 6): "the transfer learnings on average had a ~50% increase at ~25%
# competence level and ~30% increase at 75% competence level" against bootstrap.
PAPER_SPEEDUP = {0.25: 0.5, 0.75: 0.3}
# Fig. 8: the standard deviation across seeds "before convergence (t from 0 to 200)" of 500 points
VARIANCE_WINDOW = 200 / CURVE_POINTS  # the first 40% of the run
FRAMES_PER_EPISODE = 87  # "1 million frames = 115 (x100) episodes"
