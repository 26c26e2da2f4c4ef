"""Seeds until decided: a group-sequential design for comparing two runs.

A comparison looked at after 5, 10, 15 and 20 seeds per run and tested at 5% each time
rejects a true null about 13% of the time. This design keeps the rate at ``alpha`` over
all the looks (Jennison and Turnbull, *Group Sequential Methods with Applications to
Clinical Trials*, 2000, chapters 7 and 19):

* **Efficacy**: at look ``k`` (``n_k`` seeds per run, information fraction ``t_k = n_k /
  n_K``) the comparison is decided when the test's two-sided p is at most the look's
  nominal level. The levels spend ``alpha`` over the looks with Hwang, Shih and DeCani's
  function (1990), ``alpha (1 - e^{-gamma t}) / (1 - e^{-gamma})`` at ``gamma = -2``
  (``gamma=None``: Lan and DeMets' O'Brien-Fleming-type function, 1983, which spends
  less early), and are computed for the standardised statistics' canonical joint
  distribution (correlation ``sqrt(t_j / t_k)``) by numerical integration
  (``Design.levels``; for O'Brien-Fleming they are the published boundaries, tested).
  The test at each look is the report's own (``stats.compare_means``: Welch's t and the
  studentised permutation test of P(A > B), both required, its p the larger), so each
  look keeps that test's size on RL's outcomes (unequal spreads, stuck and learning
  seeds); ``benchmarks/sequential_calibration.py`` checks that the whole design keeps
  ``alpha`` on them.
* **Futility** (non-binding): from half the seeds on (``futility_from``), before the last
  look, a comparison whose conditional power under the trend it shows is below
  ``futility`` stops, undecided. Non-binding means the
  efficacy levels are computed as if it never stopped, so stopping early can only lower
  the error rate.
* **Many claims**: ``family_step`` tests the open claims of a family at a look with Holm's
  step-down over designs (Maurer and Bretz, *Statistics in Biopharmaceutical Research*
  5, 2013: the graphical approach, Holm's graph): a claim decided passes its share of
  ``alpha`` to the claims still open, whose levels are recomputed for it.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import scipy.stats as sps

GRID = 801  # points of each look's integration grid
# The default looks (seeds per run): with the default design, on normal, lognormal and
# stuck/learner outcomes, 85-92% power at an effect of one standard deviation with 14-17
# expected seeds per run, and a type-I rate below 5% (docs/statistics.md)
DEFAULT_LOOKS = (5, 10, 15, 20, 25)


def hsd_spending(t: float, alpha: float, gamma: float) -> float:
    """Hwang, Shih and DeCani's (1990) family: ``alpha (1 - e^{-gamma t}) / (1 - e^{-gamma})``
    (gamma -4 spends about as O'Brien-Fleming's does, 1 as Pocock's)."""
    if t <= 0:
        return 0.0
    if gamma == 0:
        return alpha * min(t, 1.0)
    return float(alpha * (1 - math.exp(-gamma * min(t, 1.0))) / (1 - math.exp(-gamma)))


def spent_by(t: float, alpha: float, gamma: float | None) -> float:
    """The spending function: O'Brien-Fleming-type where ``gamma`` is None, else HSD's."""
    return obf_spending(t, alpha) if gamma is None else hsd_spending(t, alpha, gamma)


def obf_spending(t: float, alpha: float) -> float:
    """Lan-DeMets O'Brien-Fleming-type two-sided alpha spent by information fraction t:
    each side spends ``2 - 2 Phi(z_{1 - alpha/4} / sqrt(t))`` of its ``alpha / 2``."""
    if t <= 0:
        return 0.0
    return float(2 * (2 * sps.norm.sf(sps.norm.isf(alpha / 4) / math.sqrt(t))))


@functools.lru_cache(maxsize=512)
def _levels(
    fractions: tuple[float, ...], alpha: float, gamma: float | None = None
) -> tuple[float, ...]:
    """The nominal two-sided levels of each look (see ``Design.levels``): on the
    standardised sum ``S_k = Z_k sqrt(t_k)`` (Brownian motion observed at ``t_k``), the
    density of the paths not yet stopped is carried on a grid over each look's
    continuation region ``(-b_k, b_k)``, and ``b_k`` solves, by Brent's method, for the
    mass the spending function gives the look (the tails of a normal increment integrated
    over the last look's grid: exact in ``b``)."""
    from scipy.optimize import brentq

    levels, spent, prev_t = [], 0.0, 0.0
    u = w = None  # the last look's grid and its density times the trapezoid weights
    for t in fractions:
        target = spent_by(t, alpha, gamma) - spent
        sd = math.sqrt(t - prev_t)
        if u is None:

            def tails(b, t=t):
                return 2 * sps.norm.sf(b / math.sqrt(t))
        else:

            def tails(b, u=u, w=w, sd=sd):
                return float(w @ (sps.norm.sf((b - u) / sd) + sps.norm.cdf((-b - u) / sd)))

        hi = 12 * math.sqrt(t)
        if tails(hi) >= target:
            b = hi
        else:
            b = brentq(lambda b, f=tails, m=target: f(b) - m, 0.0, hi, xtol=1e-10)
        spent += tails(b)
        levels.append(float(2 * sps.norm.sf(b / math.sqrt(t))))
        s = np.linspace(-b, b, GRID)
        if u is None:
            density = sps.norm.pdf(s, scale=math.sqrt(t))
        else:
            density = sps.norm.pdf((s[:, None] - u[None, :]) / sd) @ w / sd
        trap = np.full(GRID, s[1] - s[0])
        trap[[0, -1]] /= 2
        u, w, prev_t = s, density * trap, t
    return tuple(levels)


def looks_problem(looks: Sequence[int]) -> str | None:
    """What is wrong with ``looks`` as a design's seeds per run at each look (None: they
    will do)."""
    if not looks or any(b <= a for a, b in zip(looks, looks[1:])) or looks[0] < 2:
        return "give increasing seed counts per run, the first at least 2"
    return None


@dataclass(frozen=True)
class Design:
    """A group-sequential design: ``looks`` are the seeds per run at each look (increasing),
    ``alpha`` the two-sided error rate over all of them, ``futility`` the conditional power
    below which a comparison stops undecided before the last look (0: never)."""

    looks: tuple[int, ...]
    alpha: float = 0.05
    futility: float = 0.1
    futility_from: float = 0.5  # the information fraction from which futility may stop
    gamma: float | None = -2.0  # HSD's gamma; None: O'Brien-Fleming-type spending

    def __post_init__(self):
        looks = tuple(int(n) for n in self.looks)
        problem = looks_problem(looks)
        if problem:
            raise ValueError(f"looks {looks}: {problem}")
        if not 0 < self.alpha < 1:
            raise ValueError(f"alpha {self.alpha}: give a level in (0, 1)")
        object.__setattr__(self, "looks", looks)

    @property
    def fractions(self) -> tuple[float, ...]:
        return tuple(n / self.looks[-1] for n in self.looks)

    @property
    def levels(self) -> tuple[float, ...]:
        """The nominal two-sided p at or below which look k decides."""
        return _levels(self.fractions, self.alpha, self.gamma)

    def conditional_power(self, k: int, p: float) -> float:
        """The chance of deciding at the last look given look ``k``'s two-sided ``p``,
        the effect taken to be the one look ``k`` estimates (the "current trend")."""
        t = self.fractions[k]
        if t >= 1:
            return 0.0
        z = sps.norm.isf(max(p, 1e-300) / 2)
        s, drift = z * math.sqrt(t), z / math.sqrt(t)
        b = sps.norm.isf(self.levels[-1] / 2)  # the last look's boundary on Z
        return float(sps.norm.sf((b - s - drift * (1 - t)) / math.sqrt(1 - t)))

    def decide(self, k: int, p: float | None, direction: int) -> str:
        """Look ``k``'s verdict for a comparison with two-sided ``p`` and ``direction``
        (the test's: +1, -1, or 0 where its halves disagree): ``"decided"``, ``"futile"``
        (stopped, undecided) or ``"open"``. The last look closes every comparison."""
        last = k == len(self.looks) - 1
        if p is not None and direction != 0 and p <= self.levels[k]:
            return "decided"
        if last:
            return "futile"
        if p is None:
            return "open"
        late = self.fractions[k] >= self.futility_from
        if self.futility and late and self.conditional_power(k, p) < self.futility:
            return "futile"
        return "open"


def family_step(
    design: Design, k: int, ps: dict, directions: dict, undecided: int
) -> dict[str, tuple[str, float]]:
    """Look ``k`` for a family of claims that share ``design``: ``ps`` and ``directions``
    of the claims still open (by name); ``undecided`` counts the family's claims not
    decided at an earlier look (the open ones and those stopped for futility, which keep
    their share). Holm's step-down: the open claims in increasing order of p, the first
    tested with the design at ``design.alpha / m`` (``m = undecided``), each decision
    passing its share on. Returns each open claim's verdict (``Design.decide``'s words)
    and the nominal level it was tested at."""
    if undecided < len(ps):
        raise ValueError(f"undecided={undecided}: fewer than the {len(ps)} open claims")
    m = undecided
    out = {}
    order = sorted(ps, key=lambda name: (ps[name] is None, ps[name] or 1.0))
    stepping = True
    last = k == len(design.looks) - 1
    for name in order:
        share = dataclasses.replace(design, alpha=design.alpha / max(m, 1))
        verdict = share.decide(k, ps[name], directions[name])
        if verdict == "decided" and stepping:
            m -= 1
        elif verdict == "decided":  # Holm stops at the first claim it cannot decide
            verdict = "futile" if last else "open"
        else:
            stepping = False
        out[name] = (verdict, share.levels[k])
    return out
