"""Soft risk (SoR) and the cross-entropy sampler of CeSoR (Greenberg et al. 2022), ROS-free.

SoR anneals the CVaR level alpha' of CVaR-PG from a start value to the target; CeSoR also
draws each batch's leader manoeuvres (Driving Game) from a distribution p adapted by the
cross-entropy method toward bad episodes, and reweights the episodes by importance weights.
Facts and both readings of the paper: docs/algorithms.md, "Soft risk and CeSoR's sampler"
(CeSoR's code at github.com/ido90/CeSoR, 7fd7327: GCVaR.py, CEM.py, DrivingLab.py).
The leader-action order is (nothing, accelerate, decelerate, hard brake, turn) throughout.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
import math
from typing import Any, NamedTuple

import numpy as np
import torch

from mixcvar_ros.core.errors import CoreInputError
from mixcvar_ros.core.algorithms.risk import check_alpha, check_sample
from mixcvar_ros.core.runs.runstate import generator_state, restore_generator

LAB_LEADER_PROBS = (0.35, 0.30, 0.248, 0.002, 0.10)
"""CeSoR's DrivingLab leader probabilities (the same as sim_bridge.envs.driving's)."""
LEADER_COUNT_KEYS = ('leader_nothing', 'leader_accelerate', 'leader_decelerate',
                     'leader_hard_brake', 'leader_turn')
"""The Driving Game's info keys holding each leader action's count in the drawn sequence."""
N_LEADER_ACTIONS = len(LEADER_COUNT_KEYS)
SOFT_RISK_READINGS = {'cesor_code': (1.0, 0.8), 'paper_text': (0.8, 0.8)}
"""(start_alpha, fraction) per reading of the paper's "starting value for CVaR alpha is 0.8"."""
# Float slack for int(x * batch): keeps 0.16 * 400 = 63.99999... from losing an episode.
_INT_SLACK = 1e-9


def quantize_probs(probs: Sequence[float] | np.ndarray, scale: int = 10 ** 9) -> np.ndarray:
    """Return probabilities rounded to multiples of 1/scale that still sum to exactly 1.

    The graph carries them as integers (parts per 1e9); both engines sample from these.
    """
    p = np.asarray(probs, dtype=np.float64) * scale
    parts = np.floor(p)
    short = int(round(scale - parts.sum()))
    parts[np.argsort(parts - p, kind='stable')[:short]] += 1     # largest remainders first
    return parts / scale


def _finite(name: str, value: Any) -> float:
    """Return value as a finite float, or raise CoreInputError naming the field."""
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise CoreInputError(f'{name} must be a number, got {value!r}') from None
    if not math.isfinite(number):
        raise CoreInputError(f'{name} must be finite, got {value!r}')
    return number


def _check_probs(name: str, probs: Any) -> np.ndarray:
    """Return 5 non-negative probabilities summing to 1 (within 1e-6) as float64."""
    array = np.asarray(probs, dtype=np.float64)
    if array.shape != (N_LEADER_ACTIONS,):
        raise CoreInputError(f'{name} must hold {N_LEADER_ACTIONS} probabilities, '
                             f'got shape {array.shape}')
    if not np.all(np.isfinite(array)) or np.any(array < 0.0):
        raise CoreInputError(f'{name} must be finite and >= 0, got {array.tolist()}')
    if abs(array.sum() - 1.0) > 1e-6:
        raise CoreInputError(f'{name} must sum to 1 (within 1e-6), got sum {array.sum()!r}')
    return array


def _check_counts(counts: Any) -> np.ndarray:
    """Return leader-action counts as an (M, 5) float64 array of non-negative integers."""
    array = np.asarray(counts, dtype=np.float64)
    if array.ndim != 2 or array.shape[1] != N_LEADER_ACTIONS:
        raise CoreInputError(f'counts must have shape (M, {N_LEADER_ACTIONS}), '
                             f'got {array.shape}')
    if not np.all(np.isfinite(array)) or np.any(array < 0) or np.any(array != np.round(array)):
        raise CoreInputError('counts must be non-negative integers')
    return array


def _check_mask(is_reference: Any, m: int) -> np.ndarray:
    """Return a boolean mask of length m."""
    mask = np.asarray(is_reference)
    if mask.shape != (m,) or mask.dtype != np.bool_:
        raise CoreInputError(f'is_reference must be a boolean array of shape ({m},), '
                             f'got {mask.dtype} {mask.shape}')
    return mask


# ----------------------------------------------------------------------------- soft risk

@dataclass
class SoftRiskConfig:
    """SoR's soft-risk schedule alpha'(update) (GCVaR.alpha_scheduler); defaults: CeSoR's code.

    Two readings of the paper's "the starting value for CVaR alpha is 0.8": CeSoR's code
    starts at 1.0 and reaches the target after 80 % of the updates (start_alpha 1.0,
    fraction 0.8, the default); the paper's literal text starts at 0.8 (start_alpha 0.8, its
    fraction unstated; SOFT_RISK_READINGS keeps 0.8). See from_reading().
    """

    target_alpha: float           # the CVaR level reached at the end of the decay
    total_updates: int            # n_iters: the run's number of optimizer updates
    start_alpha: float = 1.0      # alpha' before and at the start of the decay
    fraction: float = 0.8         # share of total_updates by which alpha' reaches the target
    warmup: int = 0               # updates held at start_alpha before the decay begins

    def __post_init__(self) -> None:
        """Validate every field, naming the one that is wrong."""
        self.target_alpha = check_alpha(self.target_alpha)
        self.start_alpha = check_alpha(self.start_alpha)
        if self.start_alpha < self.target_alpha:
            raise CoreInputError(f'start_alpha ({self.start_alpha}) must be >= target_alpha '
                                 f'({self.target_alpha})')
        for name in ('total_updates', 'warmup'):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
                raise CoreInputError(f'{name} must be an integer, got {value!r}')
            setattr(self, name, int(value))
        if self.total_updates < 1:
            raise CoreInputError(f'total_updates must be >= 1, got {self.total_updates}')
        if self.warmup < 0:
            raise CoreInputError(f'warmup must be >= 0, got {self.warmup}')
        self.fraction = _finite('fraction', self.fraction)
        if not 0.0 <= self.fraction <= 1.0:
            raise CoreInputError(f'fraction must be in [0, 1], got {self.fraction}')

    @classmethod
    def from_reading(cls, reading: str, target_alpha: float,
                     total_updates: int) -> SoftRiskConfig:
        """Return the schedule of a named reading: 'cesor_code' or 'paper_text'."""
        if reading not in SOFT_RISK_READINGS:
            raise CoreInputError(f'reading must be one of {sorted(SOFT_RISK_READINGS)}, '
                                 f'got {reading!r}')
        start, fraction = SOFT_RISK_READINGS[reading]
        return cls(target_alpha, total_updates, start_alpha=start, fraction=fraction)

    def alpha(self, update: int) -> float:
        """Return alpha' for the update that follows `update` completed updates."""
        if isinstance(update, bool) or not isinstance(update, (int, np.integer)) or update < 0:
            raise CoreInputError(f'update must be an integer >= 0, got {update!r}')
        end = self.fraction * self.total_updates
        if update < self.warmup:
            return self.start_alpha
        if update < end:
            progress = (update - self.warmup) / (end - self.warmup)
            return self.start_alpha - progress * (self.start_alpha - self.target_alpha)
        return self.target_alpha


def soft_risk_alpha(update: int, total_updates: int, target_alpha: float,
                    start_alpha: float = 1.0, fraction: float = 0.8, warmup: int = 0) -> float:
    """Return SoR's alpha' at an update count (see SoftRiskConfig for the two readings).

    alpha' = start_alpha for update < warmup, then decays linearly to target_alpha at
    update = fraction * total_updates, and is target_alpha from there on.
    """
    config = SoftRiskConfig(target_alpha, total_updates, start_alpha, fraction, warmup)
    return config.alpha(update)


# ------------------------------------------------------------- weights and the quantile

def importance_weight(counts: np.ndarray, p0: Sequence[float] | np.ndarray,
                      p: Sequence[float] | np.ndarray, clip: float | None = 5.0) -> np.ndarray:
    """Return w = exp(sum_i c_i log(p0_i / p_i)) per sample, clipped to [1/clip, clip].

    counts: (M, 5) leader-action counts of each sample's drawn sequence; p0 the original
    probabilities, p the ones the samples were drawn from. Actions never drawn (c_i = 0)
    contribute nothing, so w is exactly 1 where p == p0. clip None: no clipping.
    """
    c = _check_counts(counts)
    original, current = _check_probs('p0', p0), _check_probs('p', p)
    if clip is not None:
        clip = _finite('clip', clip)
        if clip < 1.0:
            raise CoreInputError(f'clip must be >= 1 (or None), got {clip}')
    drawn = c > 0
    if np.any(drawn & (current[None, :] == 0.0)):
        raise CoreInputError('counts hold an action whose probability in p is 0')
    with np.errstate(divide='ignore', invalid='ignore'):
        log_ratio = np.log(original) - np.log(current)
    # 0 * log(0/p) is taken as 0: an action that was never drawn does not enter the ratio.
    log_w = np.where(drawn, c * log_ratio[None, :], 0.0).sum(axis=1)
    w = np.exp(log_w)
    if clip is not None:
        w = np.clip(w, 1.0 / clip, clip)
    return w


def underlying_quantile(returns: Any, alpha: float, weights: Any = None) -> float:
    """Return CeSoR's "underlying-quantile" estimate of the alpha-quantile of returns.

    The sorted sample's min and max are read as quantiles 1/(n+1) and n/(n+1): the level
    becomes (alpha (n+1) - 1)/(n - 1), clipped to [0, 1] (1-based rank alpha (n+1)), read by
    linear interpolation. With weights, the positions are the sorted mid-cumulative weights
    cumsum(w) - w/2 rescaled to [0, 1]; equal weights give the unweighted value.
    """
    alpha = check_alpha(alpha)
    r = check_sample(returns, 'returns')
    n = r.size
    if n == 1:
        return float(r[0])
    level = min(max((alpha * (n + 1) - 1.0) / (n - 1), 0.0), 1.0)
    if weights is None:
        return float(np.percentile(r, 100.0 * level))
    w = check_sample(weights, 'weights')
    if w.shape != r.shape:
        raise CoreInputError(f'weights has shape {w.shape}, expected {r.shape} like returns')
    if np.any(w < 0) or w.sum() <= 0:
        raise CoreInputError('weights must be >= 0 with a positive sum')
    order = np.argsort(r, kind='stable')
    r, w = r[order], w[order]
    mid = np.cumsum(w) - 0.5 * w
    span = mid[-1] - mid[0]
    if span <= 0:
        return float(r[0])
    return float(np.interp(level, (mid - mid[0]) / span, r))


# ------------------------------------------------------------------- the CVaR-PG update

class CVaRThreshold(NamedTuple):
    """The baseline q of a CeSoR/SoR CVaR-PG update and the episodes it selects."""

    q: float                # the threshold (the batch mean when alpha' = 1)
    selected: np.ndarray    # boolean s_i per episode


def cvar_threshold_and_selection(returns: Any, alpha: float, weights: Any = None,
                                 n_reference: int = 0) -> CVaRThreshold:
    """Return (q, s) of CeSoR's select_samples for one batch at the current level alpha'.

    alpha' = 1: q = mean(R) (unweighted) and every episode is selected (REINFORCE with a mean
    baseline). Otherwise q is the underlying quantile at alpha' of the first n_reference
    returns, unweighted, when n_reference > 1 (CeSoR), else of all returns with the weights;
    s_i = 1[R_i < q], strict.
    """
    alpha = check_alpha(alpha)
    r = check_sample(returns, 'returns')
    if isinstance(n_reference, bool) or not isinstance(n_reference, (int, np.integer)) \
            or not 0 <= n_reference <= r.size:
        raise CoreInputError(f'n_reference must be an integer in [0, {r.size}], '
                             f'got {n_reference!r}')
    if alpha == 1.0:
        return CVaRThreshold(float(r.mean()), np.ones(r.size, dtype=bool))
    if n_reference > 1:
        q = underlying_quantile(r[:n_reference], alpha)
    else:
        q = underlying_quantile(r, alpha, weights)
    return CVaRThreshold(q, r < q)


def weighted_cvar_pg_loss(returns: torch.Tensor, log_probs: torch.Tensor,
                          weights: torch.Tensor, q: float,
                          selected: torch.Tensor | np.ndarray | None = None) -> torch.Tensor:
    """Return L = -mean(s w (R - q) logP) / mean(s w), CeSoR's CVaR-PG loss (GCVaR.optimize).

    log_probs: (M,) per-episode sums of log pi over its decisions, with grad; returns,
    weights and q are constants. selected: the s of cvar_threshold_and_selection (pass it
    always: at alpha' = 1 it selects every episode); None means s = 1[R < q]. The division
    happens only when mean(s w) > 0; with nothing selected L is 0 (and so is its gradient).
    """
    if not isinstance(log_probs, torch.Tensor) or log_probs.ndim != 1:
        raise CoreInputError('log_probs must be a 1-D torch.Tensor')
    m = log_probs.shape[0]
    kwargs = {'dtype': log_probs.dtype, 'device': log_probs.device}
    r = torch.as_tensor(returns, **kwargs).detach()
    w = torch.as_tensor(weights, **kwargs).detach()
    if r.shape != (m,) or w.shape != (m,):
        raise CoreInputError(f'returns {tuple(r.shape)} and weights {tuple(w.shape)} must '
                             f'have shape ({m},) like log_probs')
    q = _finite('q', q)
    if selected is None:
        s = (r < q).to(log_probs.dtype)
    else:
        s = torch.as_tensor(selected, device=log_probs.device)
        if s.shape != (m,) or s.dtype != torch.bool:
            raise CoreInputError(f'selected must be a boolean mask of shape ({m},)')
        s = s.to(log_probs.dtype)
    loss = -(s * w * (r - q) * log_probs).mean()
    normaliser = (s * w).mean()
    if float(normaliser) > 0:
        loss = loss / normaliser
    return loss


# ---------------------------------------------------------------- cross-entropy sampler

@dataclass
class CESamplerConfig:
    """CeSoR's cross-entropy sampler over the 5 leader-action probabilities (CEM_Driving)."""

    original_probs: tuple[float, ...] = LAB_LEADER_PROBS    # p0: the original distribution
    ce_alpha: float = 0.2               # CE level before the reference share is taken out
    w_clip: float | None = 5.0          # clip importance weights to [1/w_clip, w_clip]
    reference_fraction: float = 0.2     # n_orig = int(fraction * batch) drawn from p0
    ref_alpha: float | None = None      # level of the reference quantile; None = target alpha
    uniform_mix: float = 0.1            # weight of the uniform distribution in each new p

    def __post_init__(self) -> None:
        """Validate every field, naming the one that is wrong."""
        self.original_probs = tuple(_check_probs('original_probs', self.original_probs))
        self.ce_alpha = _finite('ce_alpha', self.ce_alpha)
        if not 0.0 < self.ce_alpha < 1.0:
            raise CoreInputError(f'ce_alpha must be in (0, 1), got {self.ce_alpha}')
        if self.w_clip is not None:
            self.w_clip = _finite('w_clip', self.w_clip)
            if self.w_clip < 1.0:
                raise CoreInputError(f'w_clip must be >= 1 (or None), got {self.w_clip}')
        self.reference_fraction = _finite('reference_fraction', self.reference_fraction)
        if not 0.0 <= self.reference_fraction < 1.0:
            raise CoreInputError(f'reference_fraction must be in [0, 1), '
                                 f'got {self.reference_fraction}')
        if self.ref_alpha is not None:
            try:
                self.ref_alpha = check_alpha(self.ref_alpha)
            except CoreInputError as exc:
                raise CoreInputError(f'ref_alpha: {exc}') from None
        self.uniform_mix = _finite('uniform_mix', self.uniform_mix)
        if not 0.0 <= self.uniform_mix <= 1.0:
            raise CoreInputError(f'uniform_mix must be in [0, 1], got {self.uniform_mix}')


class CEUpdateInfo(NamedTuple):
    """Diagnostics of one CE step (what CeSoR records per batch)."""

    q_int: float            # plain percentile of all returns at alpha_int
    q_ref: float            # underlying quantile of the reference returns (-inf if none)
    q: float                # max(q_int, q_ref), the selection threshold
    n_selected: int         # episodes that entered p_hat (ties included)
    probs: np.ndarray       # the distribution after the step


def counts_from_infos(infos: Sequence[Mapping[str, Any]]) -> np.ndarray:
    """Return the (M, 5) leader-action counts read from Driving Game info dicts."""
    try:
        return _check_counts([[info[key] for key in LEADER_COUNT_KEYS] for info in infos])
    except KeyError as exc:
        raise CoreInputError(f'an info dict lacks the leader count {exc}') from None


class CrossEntropySampler:
    """CeSoR's CE sampler: per-episode leader probabilities, IS weights and the CE step.

    Per batch of m episodes: contexts(m) gives reset options (the first n_reference(m) from
    p0, the rest from probs); weights() their IS weights (before update(), which moves p);
    update() the CE step. Its only random draws (tie filling) use its own seeded Generator.
    """

    def __init__(self, config: CESamplerConfig | None = None, seed: int = 0) -> None:
        """Start at p = p0 with a Generator seeded by `seed`."""
        self.config = config if config is not None else CESamplerConfig()
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise CoreInputError(f'seed must be an integer >= 0, got {seed!r}')
        self.original = np.asarray(self.config.original_probs, dtype=np.float64)
        self._probs = self.original.copy()
        self.rng = np.random.default_rng(int(seed))
        self.updates = 0
        self.last_update: CEUpdateInfo | None = None

    @property
    def probs(self) -> np.ndarray:
        """Return a copy of the current leader-action probabilities p."""
        return self._probs.copy()

    def n_reference(self, m: int) -> int:
        """Return n_orig = int(reference_fraction * m), the batch's reference episodes."""
        if isinstance(m, bool) or not isinstance(m, (int, np.integer)) or m < 1:
            raise CoreInputError(f'm must be an integer >= 1, got {m!r}')
        return int(self.config.reference_fraction * m + _INT_SLACK)

    def reference_mask(self, m: int) -> np.ndarray:
        """Return the boolean mask of the reference episodes (the first n_orig) of a batch."""
        return np.arange(m) < self.n_reference(m)

    def contexts(self, m: int) -> list[dict[str, list[float]]]:
        """Return m reset options {'leader_probs': [...]}: n_orig with p0, then the current p."""
        n_orig = self.n_reference(m)
        original, current = (quantize_probs(p).tolist() for p in (self.original, self._probs))
        return [{'leader_probs': list(original if i < n_orig else current)} for i in range(m)]

    def weights(self, counts: np.ndarray, is_reference: np.ndarray) -> np.ndarray:
        """Return each episode's IS weight under the current p; 1 for reference episodes."""
        c = _check_counts(counts)
        mask = _check_mask(is_reference, c.shape[0])
        w = importance_weight(c, self.original, self._probs, self.config.w_clip)
        w[mask] = 1.0
        return w

    def update(self, returns: Any, counts: np.ndarray, is_reference: np.ndarray,
               target_alpha: float) -> np.ndarray:
        """Apply CeSoR's CE step (CEM.update) to a batch drawn from p; return the new p.

        alpha_int = ce_alpha (1 - n_orig / batch); q = max(q_int, q_ref); episodes with
        R < q are selected, filled with random ties R == q up to int(alpha_int * batch);
        p_i = (1 - mix) p_hat_i + mix / 5 for the first 4 actions, the last takes the rest.
        """
        r = check_sample(returns, 'returns')
        c = _check_counts(counts)
        if c.shape[0] != r.size:
            raise CoreInputError(f'counts has {c.shape[0]} rows, expected {r.size} like returns')
        mask = _check_mask(is_reference, r.size)
        totals = c.sum(axis=1)
        if np.any(totals <= 0):
            raise CoreInputError('every episode must have at least one leader action')
        target_alpha = check_alpha(target_alpha)
        cfg = self.config
        ref_alpha = cfg.ref_alpha if cfg.ref_alpha is not None else target_alpha
        w = self.weights(c, mask)

        batch, n_orig = r.size, int(mask.sum())
        alpha_int = cfg.ce_alpha * (1.0 - n_orig / batch)
        q_int = float(np.percentile(r, 100.0 * alpha_int))
        q_ref = underlying_quantile(r[mask], ref_alpha) if n_orig > 0 else -math.inf
        q = max(q_int, q_ref)
        selected = r < q
        missing = int(alpha_int * batch + _INT_SLACK) - int(selected.sum())
        if missing > 0:
            ties = np.flatnonzero(r == q)
            # Draw only when there are more ties than places, so the RNG moves only then.
            if missing < ties.size:
                ties = self.rng.choice(ties, size=missing, replace=False)
            selected[ties] = True

        if selected.any():
            fractions = c[selected] / totals[selected, None]
            w_sel = w[selected]
            p_hat = (w_sel[:, None] * fractions).sum(axis=0) / w_sel.sum()
            new = np.empty(N_LEADER_ACTIONS)
            new[:-1] = (1.0 - cfg.uniform_mix) * p_hat[:-1] + cfg.uniform_mix / N_LEADER_ACTIONS
            new[-1] = 1.0 - new[:-1].sum()
            self._probs = quantize_probs(new)     # what the episodes are drawn from
        self.updates += 1
        self.last_update = CEUpdateInfo(q_int, q_ref, q, int(selected.sum()), self.probs)
        return self.probs

    def state(self) -> dict[str, Any]:
        """Return what resuming needs: p, the update count and the Generator state."""
        return {'probs': self._probs.copy(), 'updates': self.updates,
                'rng': generator_state(self.rng)}

    def load_state(self, state: Mapping[str, Any]) -> None:
        """Restore p, the update count and the Generator from state()."""
        try:
            probs, updates, rng = state['probs'], state['updates'], state['rng']
        except (KeyError, TypeError) as exc:
            raise CoreInputError(f'sampler state lacks {exc}') from None
        self._probs = _check_probs('state probs', probs).copy()
        self.updates = int(updates)
        restore_generator(self.rng, rng)
