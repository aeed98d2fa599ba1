"""Sequence planner of thesis 4.3.2 (eqs. 4.22–4.23).

Given parts with pick and place positions (3-vectors in the world frame {W}, metres) and
precedence constraints (a predecessor mapping), the planner answers:

* ``admissible(placed)`` — the admissible next parts A_adm(S) (every predecessor placed);
* ``step_cost(x, k)`` — eq. 4.22, c(x, k) = ||x - p_k^pick|| + ||p_k^pick - p_k^place||;
* ``sequence_cost(x0, placed, seq)`` — eq. 4.23 for an arbitrary (admissible) sequence;
* ``plan(x0, placed)`` — the optimal completion sigma* by dynamic programming with
  memoisation over the discrete state (S, x), where after the first step x is always the place
  position of the last placed part, so the memo key is (S as a bitmask, last part) and the
  table is shared by every query on the same planner (it does not depend on x0);
* ``marginal_cost(x0, placed, k)`` — c(x0, k) + optimal cost-to-go after placing k;
* ``suboptimality(x0, placed, k)`` — marginal cost of k minus the optimal cost (>= 0).

The planner takes plain data (names, positions, predecessors) so that any task model can
feed it. Ties between equally good plans are broken towards the part listed first, so the
returned plan is the lexicographically first optimal sequence in the order of ``parts``.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import numpy as np

from .config import ParameterError

__all__ = ["Plan", "SequencePlanner", "InadmissibleSequenceError"]

#: Two sequence costs closer than this [m] count as equal when breaking ties (far below any
#: physically meaningful path-length difference, far above float round-off of a sum of ~10
#: distances of order 1 m).
_TIE_TOLERANCE_M = 1e-9


class InadmissibleSequenceError(ParameterError):
    """A queried part or sequence violates the precedence constraints (the message says which)."""


@dataclasses.dataclass(frozen=True)
class Plan:
    """An optimal completion: the part sequence and its cost J_seq [m] (eq. 4.23)."""

    sequence: tuple[str, ...]
    cost: float

    @property
    def next_part(self) -> str | None:
        return self.sequence[0] if self.sequence else None


def _position(value: Any, field: str) -> np.ndarray:
    a = np.array(value, dtype=float).reshape(-1)
    if a.shape != (3,):
        raise ParameterError(f"{field} must be a 3-vector (world frame, metres), got shape {a.shape}")
    if not np.isfinite(a).all():
        raise ParameterError(f"{field} must be finite, got {a.tolist()}")
    return a


class SequencePlanner:
    """Precedence-constrained pick-and-place sequence planner (thesis 4.3.2).

    Parameters
    ----------
    parts:
        Part names; their order is the tie-break order.
    pick, place:
        ``name -> (3,)`` pick and place positions in {W} [m].
    predecessors:
        ``name -> iterable of names`` that must be placed before it (missing = none).
    """

    def __init__(
        self,
        parts: Sequence[str],
        pick: Mapping[str, Any],
        place: Mapping[str, Any],
        predecessors: Mapping[str, Iterable[str]] | None = None,
    ) -> None:
        names = tuple(str(p) for p in parts)
        if not names:
            raise ParameterError("planner needs at least one part")
        if len(set(names)) != len(names):
            dup = sorted({n for n in names if names.count(n) > 1})
            raise ParameterError(f"planner parts must be unique; duplicated: {dup}")
        if len(names) > 20:
            raise ParameterError(f"planner supports at most 20 parts (2^n memo states), got {len(names)}")
        self.parts: tuple[str, ...] = names
        self._index = {n: i for i, n in enumerate(names)}
        for label, table in (("pick", pick), ("place", place)):
            missing = [n for n in names if n not in table]
            if missing:
                raise ParameterError(f"planner {label} positions missing for part(s) {missing}")
            extra = sorted(set(table) - set(names))
            if extra:
                raise ParameterError(f"planner {label} positions given for unknown part(s) {extra}; parts: {list(names)}")
        self._pick = np.stack([_position(pick[n], f"pick[{n}]") for n in names])
        self._place = np.stack([_position(place[n], f"place[{n}]") for n in names])
        preds = dict(predecessors or {})
        unknown = sorted(set(preds) - set(names))
        if unknown:
            raise ParameterError(f"predecessors given for unknown part(s) {unknown}; parts: {list(names)}")
        masks = []
        for n in names:
            ps = tuple(preds.get(n, ()))
            bad = [p for p in ps if p not in self._index]
            if bad:
                raise ParameterError(f"predecessors[{n}] names unknown part(s) {bad}; parts: {list(names)}")
            if n in ps:
                raise ParameterError(f"predecessors[{n}] contains the part itself")
            masks.append(sum(1 << self._index[p] for p in ps))
        self._pred_mask = tuple(masks)
        self.predecessors: Mapping[str, frozenset[str]] = {
            n: frozenset(preds.get(n, ())) for n in names
        }
        self._check_acyclic()
        self._full = (1 << len(names)) - 1
        # eq. 4.22 split: the pick->place leg is fixed per part, the transfer leg depends on x
        self._carry = np.linalg.norm(self._pick - self._place, axis=1)
        # transfer[j, k] = ||place_j - pick_k||: from the last placed part j to part k
        self._transfer = np.linalg.norm(self._place[:, None, :] - self._pick[None, :, :], axis=2)
        self._memo: dict[tuple[int, int], tuple[float, int]] = {}

    # ----------------------------------------------------------------------------------------
    def _check_acyclic(self) -> None:
        state: dict[int, int] = {}  # 1 = visiting, 2 = done

        def visit(i: int, path: list[int]) -> None:
            if state.get(i) == 2:
                return
            if state.get(i) == 1:
                cyc = path[path.index(i):] + [i]
                raise ParameterError(
                    "precedence constraints contain a cycle: " + " -> ".join(self.parts[j] for j in cyc)
                )
            state[i] = 1
            m = self._pred_mask[i]
            for j in range(len(self.parts)):
                if m >> j & 1:
                    visit(j, path + [i])
            state[i] = 2

        for i in range(len(self.parts)):
            visit(i, [])

    def _mask(self, placed: Iterable[str]) -> int:
        m = 0
        for n in placed:
            if n not in self._index:
                raise ParameterError(f"placed part {n!r} is unknown; parts: {list(self.parts)}")
            m |= 1 << self._index[n]
        return m

    def _check_placed(self, mask: int) -> None:
        for i in range(len(self.parts)):
            if mask >> i & 1 and (self._pred_mask[i] & ~mask):
                missing = [self.parts[j] for j in range(len(self.parts)) if (self._pred_mask[i] & ~mask) >> j & 1]
                raise InadmissibleSequenceError(
                    f"placed set is inconsistent: {self.parts[i]!r} is placed but its predecessor(s) {missing} are not"
                )

    def _admissible_idx(self, mask: int) -> list[int]:
        return [
            i
            for i in range(len(self.parts))
            if not mask >> i & 1 and (self._pred_mask[i] & ~mask) == 0
        ]

    def _value(self, mask: int, last: int) -> tuple[float, int]:
        """Optimal cost-to-go from the place position of ``last`` with ``mask`` placed, and
        the optimal next index (-1 when done). Memoised over (S, x) = (mask, last)."""
        key = (mask, last)
        hit = self._memo.get(key)
        if hit is not None:
            return hit
        if mask == self._full:
            out = (0.0, -1)
        else:
            best, arg = math.inf, -1
            for k in self._admissible_idx(mask):
                c = self._transfer[last, k] + self._carry[k] + self._value(mask | 1 << k, k)[0]
                if c < best - _TIE_TOLERANCE_M:
                    best, arg = c, k
            out = (best, arg)
        self._memo[key] = out
        return out

    def _first_step(self, x0: np.ndarray, mask: int) -> list[tuple[float, int]]:
        out = []
        for k in self._admissible_idx(mask):
            c0 = float(np.linalg.norm(x0 - self._pick[k])) + self._carry[k]
            out.append((c0 + self._value(mask | 1 << k, k)[0], k))
        return out

    # ----------------------------------------------------------------------------------------
    # queries
    # ----------------------------------------------------------------------------------------
    def admissible(self, placed: Iterable[str] = ()) -> frozenset[str]:
        """A_adm(S): unplaced parts whose predecessors are all in ``placed``."""
        mask = self._mask(placed)
        return frozenset(self.parts[i] for i in self._admissible_idx(mask))

    def is_admissible(self, part: str, placed: Iterable[str] = ()) -> bool:
        """Whether ``part`` may be placed next given ``placed``."""
        if part not in self._index:
            raise ParameterError(f"part {part!r} is unknown; parts: {list(self.parts)}")
        return part in self.admissible(placed)

    def step_cost(self, x: Any, part: str) -> float:
        """Eq. 4.22: ||x - p_k^pick|| + ||p_k^pick - p_k^place|| [m]."""
        if part not in self._index:
            raise ParameterError(f"part {part!r} is unknown; parts: {list(self.parts)}")
        k = self._index[part]
        return float(np.linalg.norm(_position(x, "x") - self._pick[k]) + self._carry[k])

    def sequence_cost(self, x0: Any, placed: Iterable[str], sequence: Sequence[str]) -> float:
        """Eq. 4.23: the cost of ``sequence`` from pose ``x0`` with ``placed`` already placed.

        Raises :class:`InadmissibleSequenceError` naming the first step that breaks the
        precedence constraints (or repeats a placed part)."""
        x = _position(x0, "x0")
        mask = self._mask(placed)
        self._check_placed(mask)
        total = 0.0
        for j, part in enumerate(sequence):
            if part not in self._index:
                raise ParameterError(f"sequence[{j}] = {part!r} is unknown; parts: {list(self.parts)}")
            k = self._index[part]
            if mask >> k & 1:
                raise InadmissibleSequenceError(f"sequence[{j}] = {part!r} is already placed")
            missing = self._pred_mask[k] & ~mask
            if missing:
                names = [self.parts[i] for i in range(len(self.parts)) if missing >> i & 1]
                raise InadmissibleSequenceError(
                    f"sequence[{j}] = {part!r} is not admissible: predecessor(s) {names} not yet placed"
                )
            total += float(np.linalg.norm(x - self._pick[k])) + self._carry[k]
            x = self._place[k]
            mask |= 1 << k
        return total

    def plan(self, x0: Any, placed: Iterable[str] = ()) -> Plan:
        """The optimal completion sigma* of the remaining parts from ``x0`` (eq. 4.23)."""
        x = _position(x0, "x0")
        mask = self._mask(placed)
        self._check_placed(mask)
        if mask == self._full:
            return Plan((), 0.0)
        best, arg = math.inf, -1
        for c, k in self._first_step(x, mask):
            if c < best - _TIE_TOLERANCE_M:
                best, arg = c, k
        seq = [arg]
        m, last = mask | 1 << arg, arg
        while m != self._full:
            _, nxt = self._value(m, last)
            seq.append(nxt)
            m, last = m | 1 << nxt, nxt
        return Plan(tuple(self.parts[i] for i in seq), float(best))

    def recommend(self, x0: Any, placed: Iterable[str] = ()) -> str | None:
        """The planner's recommended next part k* (``None`` when everything is placed)."""
        return self.plan(x0, placed).next_part

    def cost_to_go(self, x0: Any, placed: Iterable[str] = ()) -> float:
        """The optimal remaining cost J_seq(x0, S, sigma*) [m]."""
        return self.plan(x0, placed).cost

    def marginal_cost(self, x0: Any, placed: Iterable[str], first: str) -> float:
        """c(x0, k) + optimal future cost after placing ``first`` [m]; ``first`` must be
        admissible (else :class:`InadmissibleSequenceError`)."""
        x = _position(x0, "x0")
        mask = self._mask(placed)
        self._check_placed(mask)
        if first not in self._index:
            raise ParameterError(f"part {first!r} is unknown; parts: {list(self.parts)}")
        k = self._index[first]
        if k not in self._admissible_idx(mask):
            raise InadmissibleSequenceError(
                f"part {first!r} is not admissible given placed {sorted(self.parts[i] for i in range(len(self.parts)) if mask >> i & 1)}"
            )
        return float(np.linalg.norm(x - self._pick[k]) + self._carry[k] + self._value(mask | 1 << k, k)[0])

    def suboptimality(self, x0: Any, placed: Iterable[str], preferred: str) -> float:
        """How much longer [m] the best plan starting with ``preferred`` is than the optimum."""
        return max(0.0, self.marginal_cost(x0, placed, preferred) - self.cost_to_go(x0, placed))
