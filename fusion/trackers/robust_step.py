"""One step of robust fusion inside a tracker (the policy of :mod:`fusion.robust`, applied).

``RobustStep.fuse(group)`` takes the measurements that end at one step, all tested against the
belief *before* any of them is fused (so the order estimators run in does not matter and a
confident input cannot shape the belief an honest one is then judged by):

0. extend each source's own motion since contact by its measurement and test those chains
   (:mod:`fusion.chains`): a source whose chain left a unique majority of three or more has
   drifted and is refused until a trial chain of its own agrees with the trusted ones again
   (``drift``);
1. project each onto the common span ``[c, t]`` (``c`` = the latest anchor) through the
   tracker's ``_relative`` belief; test every pair (chi-square, both covariances);
2. all agree -> fuse all; strict majority -> the minority's covariance is scaled by DCS
   (``MINORITY_PHI``) against the majority's information mean and its source's reliability decays
   (refused as an ``outlier`` once the scaling exceeds ``REJECT_INFLATION / RELIABILITY_FLOOR``); no majority -> one
   reliability-weighted mixture over ``[c, t]`` replaces the group (``Cover`` keeps each
   input's chain inside it), ``disagreement`` is counted and flagged;
3. each resulting measurement's covariance is divided by its source's reliability and scaled
   by DCS against the track (chi-square of its innovation); beyond ``REJECT_INFLATION`` (~31
   sigma) it is refused as an ``outlier``, otherwise it is fused (``downweighted`` if scaled).

The tests of 1-3 weigh each measurement by its source's claim for one hop
(``tracker.tested``, :func:`fusion.consistency.first_hop`, of the measurement as it came: a
learned window's motion term widens only what is fused); what is fused carries the chained
covariance. The chain term widens the ``j``-th hop so that a chain of independent factors
claims the correlated error the source's chain has; one measurement against another over a
common span is no chain, and tested by the widened claim a window late in a long grasp passed
with an error several times its own (docs/robustness.md section 17).
"""

from __future__ import annotations

import numpy as np

from fusion import robust
from fusion.chains import SourceChains, anchor_reaching, voter
from fusion.consistency import INPUT_GROUP, SCALE_VAR, SHARED_RHO, informative, scale_covariance
from fusion.robust import RELIABILITY_FLOOR
from fusion.types import Measurement, derived

REJECT_INFLATION = 1e3   # DCS inflation beyond which a measurement carries < 0.1 % of its information
#: chains that must agree to find another drifting: with two, a wide chain that is itself far
#: off (a DGML chain 18 mm off on an unknown bottle, claiming 3.5 mm) sides with a drifting one
#: against the honest third
CHAIN_MAJORITY = 3
PROBATION = 20           # fewest steps a source found drifting is refused
MINORITY_PHI = 1.0       # DCS parameter for a minority already known inconsistent with the majority
#                          (Agarwal et al.'s default): chi2 49 -> covariance x625, not x4 as with the gate


def shared_input_scaled(group: list[Measurement]) -> list[Measurement]:
    """Sources that read the same sensor image (:data:`fusion.consistency.INPUT_GROUP`) have
    correlated errors: with ``k`` informative ones over one step and their correlation ``rho``
    (``extras["shared_rho"]``, the largest of them), each covariance is scaled by
    ``1 + rho (k - 1)``, so that fusing them claims what ``k`` correlated inputs carry (equal
    variances: ``C (1 + rho (k - 1)) / k``) and not ``C / k``. The share a tracker added for
    a scale error (``extras["scale_var"]``: the sensor's mm per pixel, one factor for all of
    them) is fully shared: it is scaled by ``k``, so that their fusion keeps it whole."""
    members: dict[str, list[int]] = {}
    for k, m in enumerate(group):
        g = INPUT_GROUP.get(m.source)
        if g is not None and informative(m):
            members.setdefault(g, []).append(k)
    out = list(group)
    for idx in (v for v in members.values() if len(v) > 1):
        rho = max(float(group[k].extras.get(SHARED_RHO, 0.0)) for k in idx)
        for k in idx:
            out[k] = _shared(group[k], 1.0 + rho * (len(idx) - 1), len(idx))
    return out


def _shared(m: Measurement, factor: float, k: int) -> Measurement:
    """``m``'s own share scaled by ``factor``, its scale share (if any) by ``k``."""
    var = float(m.extras.get(SCALE_VAR, 0.0))
    if not var > 0.0:
        return _scaled(m, factor)
    sc = scale_covariance(m.mean, var)
    return derived(m, covariance=(m.covariance - sc) * factor + sc * k)


def _scaled(m: Measurement, factor: float) -> Measurement:
    """``m`` with its covariance times ``factor`` (> 0, finite: every caller's factor is bounded
    by the rejection limits), a derived value that needs no re-check (:func:`fusion.types.derived`)."""
    return m if factor == 1.0 else derived(m, covariance=m.covariance * factor)


class RobustStep:
    """Per-tracker robust-fusion state (reliabilities, disagreement cover) and the step policy."""

    def __init__(self, tracker) -> None:
        self.tracker = tracker
        self.reliability = robust.Reliability()
        self.cover = robust.Cover(recent=tracker.health.recent)
        self.chains = SourceChains(first=tracker._first)
        self._drifting: dict[str, tuple[int, int]] = {}   # source -> (trial's start, probation)
        self._clean: dict[str, int] = {}      # source -> step its chain was last taken back
        self._trial = SourceChains(first=tracker._first)   # drifting sources since their trial

    def fuse(self, group: list[Measurement]) -> None:
        tr, phi = self.tracker, self.tracker.gate_chi2
        drifting = self._chain_test(group, phi)
        if any(informative(m) and m.source not in drifting for m in group):
            for _ in (m for m in group if m.source in drifting):
                tr.health.reject("outlier")
            group = [m for m in group if m.source not in drifting]
        tested = shared_input_scaled([tr.tested(m) for m in group])
        group = shared_input_scaled(group)
        if not group:
            return
        c = max(m.i0 for m in group)
        props = [self._project(m, c) for m in tested]
        chi = robust.pair_matrix(props)
        if np.all(chi <= phi):
            plan = self._agreed(group, tested, range(len(group)))
        else:
            members = robust.consensus(chi, phi)
            plan = [self._merged(group, c)] if members is None else \
                self._agreed(group, tested, members) + self._minority(group, tested, props, members)
        nis = [tr._innovation(t) for _, _, t in plan]   # all against the same pre-step belief
        for (m, originals, _), x in zip(plan, nis):
            inflation = robust.dcs_inflation(x, phi)
            if inflation > REJECT_INFLATION:
                for o in originals:
                    tr.health.reject("outlier")
                    self.reliability.disagree(o.source)
                continue
            if inflation > 1.0:
                tr.health.event("downweighted")
                for o in originals:
                    self.reliability.disagree(o.source)
            tr._commit(_scaled(m, inflation), originals, x)

    def _chain_test(self, group: list[Measurement], phi: float) -> set[str]:
        """Extend each source's own motion since contact (:class:`fusion.chains.SourceChains`)
        by its measurement in ``group`` and test the chains that vote. With a unique strict
        majority of at least :data:`CHAIN_MAJORITY` chains that agree among themselves (a wide
        chain agreeing with two that disagree makes two majorities: none), a chain beyond
        ``phi`` of the majority's mean has *drifted*: its source is returned (refused while
        another informative source reports; alone it is weighed by its reliability like any
        other) and its reliability halves, again at each failed trial. A trial chain of its own,
        started at the majority's mean, must agree with the trusted voters' motion over a
        probation twice as long as the drift took to show (at least :data:`PROBATION` steps),
        else the trial starts again: a glitch costs one probation, a drift keeps it out."""
        at = self._extend(self.chains, group, seed=True)
        step = group[0].i1
        found = self._drifted(at, phi) if len(at) > CHAIN_MAJORITY else {}
        trial = self._extend(self._trial, [m for m in group if m.source in self._drifting])
        for s, mean in found.items():
            if s not in self._drifting:
                span = max(PROBATION, 2 * (step - self._clean.get(s, self.chains.first)))
                self._start_trial(s, at[s][1], mean, step, span)
                self.reliability.disagree(s)
        trusted = {v: at[v][0] for v in at if v not in self._drifting}
        for s in [s for s, (f, span) in self._drifting.items() if step >= f + span and s in trial]:
            self._judge(s, trial[s][1], trusted, step, phi)
        if self._drifting:
            self.tracker.health.event("drift")
        return set(self._drifting)

    def _start_trial(self, s: str, m: Measurement, mean: np.ndarray, step: int, span: int) -> None:
        """Refuse ``s`` from ``step`` for ``span`` steps, its trial chain starting at ``mean``."""
        self._drifting[s] = (step, span)
        self._trial.seed(s, m.i0, anchor_reaching(mean, m.mean), np.zeros((3, 3)))
        self._trial.seed(s, m.i1, mean, np.zeros((3, 3)))

    def _judge(self, s: str, m: Measurement, trusted: dict, step: int, phi: float) -> None:
        """End drifting ``s``'s probation: back (its chain moved onto the trial's) when its
        motion since the trial began agrees with the trusted voters' information mean over the
        same steps; else a new trial from their mean now (nothing without trusted voters).
        ``trusted``: their chains at ``step``."""
        f, span = self._drifting[s]
        others = [o for o in (self.chains.since(v, f, step) for v in trusted) if o is not None]
        own = self._trial.since(s, f, step)
        if own is None or not others:
            return
        back = self._trial.base(s, step)
        if back is not None and robust.pair_chi2(*own, *robust.information_mean(others)) <= phi:
            del self._drifting[s]
            self._clean[s] = step
            self.chains.reseed(s, m.i0, m.i1, m.mean, back[0])
            return
        mean, _ = robust.information_mean(list(trusted.values()))
        self._start_trial(s, m, mean, step, span)
        self.reliability.disagree(s)

    def _extend(self, chains: SourceChains, group: list[Measurement], *, seed: bool = False) -> dict:
        """``{source: ((pose, cov), measurement)}`` of the voting chains ``group`` extends
        (``seed``: a source without a chain at its anchor starts one from the track)."""
        at = {}
        for m in group:
            if not informative(m):
                continue
            if seed and chains.base(m.source, m.i0) is None and not self._seed(m):
                continue
            chain = chains.extend(m.source, m.i0, m.i1, m.mean, m.covariance)
            if chain is not None and voter(chain[1]):
                at[m.source] = (chain, m)
        return at

    def _drifted(self, at: dict, phi: float) -> dict[str, np.ndarray]:
        """The voters beyond ``phi`` of the chains' unique majority (none without one), each
        with the majority's information mean (3,)."""
        names = sorted(at)
        chains = [at[s][0] for s in names]
        chi = robust.pair_matrix(chains)
        members = None if np.all(chi <= phi) else robust.consensus(chi, phi, unique=True)
        if members is None or len(members) < CHAIN_MAJORITY:
            return {}
        mean, cov = robust.information_mean([chains[k] for k in members])
        return {s: mean for k, s in enumerate(names)
                if k not in members and robust.pair_chi2(chains[k][0], chains[k][1], mean, cov) > phi}

    def _seed(self, m: Measurement) -> bool:
        """Start ``m``'s source's chain at its anchor from the track's belief there (a source
        that begins late or after a gap); False when the back-end no longer holds the steps."""
        tr = self.tracker
        if not (tr._has(m.i0) and tr._has(tr._first)):
            return False
        self.chains.seed(m.source, m.i0, *tr._relative(tr._first, m.i0))
        return True

    def _project(self, m: Measurement, c: int) -> tuple[np.ndarray, np.ndarray]:
        if m.i0 == c:
            return m.mean, m.covariance
        rel, rel_cov = self.tracker._relative(m.i0, c)
        return robust.project(rel, rel_cov, m.mean, m.covariance)

    def _agreed(self, group, tested, members) -> list:
        """``(fused, [original], tested)`` for each agreeing member, scaled by its reliability."""
        out = []
        for k in members:
            m = group[k]
            self.reliability.agree(m.source)
            w = 1.0 / self.reliability.weight(m.source)
            out.append((_scaled(m, w), [m], _scaled(tested[k], w)))
        return out

    def _merged(self, group, c: int) -> tuple:
        """The no-majority mixture of the fused (chained) claims, tested as it is fused."""
        m = self._merge(group, [self._project(g, c) for g in group], c)
        return m, group, m

    def _minority(self, group, tested, props, members) -> list:
        z, cov = robust.information_mean([props[k] for k in members])
        out = []
        for k, m in enumerate(group):
            if k in members:
                continue
            self.reliability.disagree(m.source)
            self.tracker.health.event("downweighted")
            za, ca = props[k]
            chi2 = robust.pair_chi2(za, ca, z, cov)
            factor = robust.dcs_inflation(chi2, MINORITY_PHI) / self.reliability.weight(m.source)
            if factor > REJECT_INFLATION / RELIABILITY_FLOOR:   # nothing left of it: refused
                self.tracker.health.reject("outlier")
                continue
            out.append((_scaled(m, factor), [m], _scaled(tested[k], factor)))
        return out

    def _merge(self, group, props, c: int) -> Measurement:
        """No majority: never pick one. The reliability-weighted mixture of all over ``[c, t]``."""
        tr = self.tracker
        weights = [self.reliability.weight(m.source) for m in group]
        mean, cov, dev = robust.mixture(props, weights)
        first = min(range(len(group)), key=lambda k: (group[k].source, k))   # Cover's sign convention
        theta = float(tr._predict(c)[0][2] + mean[2])
        cov = self.cover.widen(step=group[0].i1, theta=theta, deviation=dev[first], cov=cov)
        tr.health.event("disagreement")
        health = tuple(dict.fromkeys(h for m in group for h in m.health))
        t1 = max(m.t1 for m in group)
        return Measurement(mean=mean, covariance=cov, i0=c, i1=group[0].i1, t0=min(tr._stamp(c), t1), t1=t1,
                           source="+".join(sorted({m.source for m in group})), health=health)
