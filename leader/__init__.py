"""teleonudge.leader — recommenders that reason through the follower model (thesis 4.1).

Public API
----------
* :class:`~teleonudge.leader.stackelberg.StackelbergLeader` (``StackelbergLeader(params, gains,
  config, operator, observation, catalogue, ranges, base)``) — the receding-horizon leader over
  discrete candidates (eqs. 4.13-4.14); a :class:`~teleonudge.models.vocabulary.Recommender`:
  ``decide(snapshot) -> Nudge`` (plant snapshots in {W}; mapping in
  :mod:`teleonudge.leader.tracker`), ``observe(outcome)``; model-level entry points
  ``decide_state(point)`` (decides and commits to the budget ledger), ``evaluate(point)`` (the
  full :class:`~teleonudge.leader.stackelberg.Decision`, nothing committed), ``point(...)``
  (a :class:`~teleonudge.leader.prediction.DecisionPoint` from model quantities) and
  ``snapshot_point(snapshot)``.
* :class:`~teleonudge.leader.bilevel.BilevelLeader` (``BilevelLeader(stackelberg_leader)``) —
  the continuous bilevel leader (eq. 4.2, IPOPT via CasADi), warm-started at the discrete
  choice; the same protocol, plus ``solve(point)``.
* :class:`~teleonudge.leader.prediction.PredictionModel` — the batched prediction of the
  follower (``prepare(point, candidates)`` -> :class:`~teleonudge.leader.prediction.Prepared`,
  ``rollout(prepared, engine)`` -> :class:`~teleonudge.leader.prediction.RolloutResult`);
  :mod:`teleonudge.leader.reference` the per-candidate specification it reproduces (1e-10);
  :mod:`teleonudge.leader.kernels` its compiled engine (numba).
* :class:`~teleonudge.leader.config.LeaderConfig` (``configs/leader.toml``: horizon, cost weights,
  candidate grid, choice rule, budgets, snapshot frame, guards, bilevel settings).

Every decision's reasons (candidate costs and terms, predicted posterior variances, the
choice, the predicted improvement, and every rejection by budget, cool-down, threshold or
guard) are in ``Nudge.diagnostics``, JSON-serialisable for the plant's recommender log.

What the leader shows about its model (thesis 4.2)
--------------------------------------------------
Second limitation, reproduced as a property of the model, not a bug: the leader cost rewards
a tighter belief wherever the variance is large, so with the default weights the leader picks
the *distance cue* when the belief is uncertain far from the target — where a human does not
yet need precise numbers — and not near the target, where the visual estimate is already good
and the marginal benefit small (``tests/leader/test_leader_decisions.py``). First limitation,
seen in the plant: the free-space follower model scores a workspace-scale change that jumps the
commanded robot pose as free motion; in contact it jammed the peg. The guards
(``[leader.guards]``) reject what the model cannot be trusted with, and say so.
"""
