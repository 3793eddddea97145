"""Compiled loops of the batch engine: learner scores, moving median, entropies, and the
vote-and-oracle scan, each bit-identical to the numpy kernels of ``ensemble`` and to
``np.median`` as the per-sample engine runs them.

Only exact operations run compiled, in numpy's order: additions, products, divisions,
comparisons and an order statistic. ``exp`` and ``log`` stay numpy's own (its float64 loops
need not be the C library's), so learner i's chunk ticks ``lo[i]`` .. ``hi[i]`` pass through
flat buffers: scores out, numpy's exp, normalise and median, numpy's log, entropies. Buffer
position of tick t of learner i: ``offsets[i] + t − lo[i]``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, TypeVar, cast

import numba
import numpy as np
from numpy.typing import NDArray

from orthosis.algorithm.ensemble import NO_LABEL
from orthosis.array_types import FloatArray
from orthosis.intents import N_CLASSES

_LN3 = math.log(3.0)
NOT_FINITE = N_CLASSES  # ``best`` code: the top score is ±inf or NaN, so Φ is NaN
_Function = TypeVar("_Function", bound=Callable[..., Any])


def compiled(function: _Function) -> _Function:
    """Compile with numba (no fast-math: IEEE operations as written), cached on disk."""
    return cast(_Function, numba.njit(cache=True, nogil=True)(function))


def _inlined(function: _Function) -> _Function:
    """As ``compiled``, and inlined where it is called (a hot inner step)."""
    return cast(_Function, numba.njit(cache=True, nogil=True, inline="always")(function))


@compiled
def plan_ranges(
    fresh: NDArray[np.int64],
    target: int,
    lo: NDArray[np.int64],
    hi: NDArray[np.int64],
    offsets: NDArray[np.int64],
) -> tuple[int, int]:
    """The ranges to compute so that every learner is fresh up to ``target``: learner i's
    ticks ``fresh[i]`` .. ``target`` if it is behind (``fresh`` moves on), none otherwise, and
    their buffer ``offsets``. Returns the buffer size and the ticks every learner is fresh to.
    """
    size = 0
    lowest = fresh.max()
    for i in range(fresh.shape[0]):
        offsets[i] = size
        if fresh[i] < target:
            lo[i] = fresh[i]
            hi[i] = target
            size += target - fresh[i]
            fresh[i] = target
        else:
            lo[i] = 0
            hi[i] = 0
        lowest = min(lowest, fresh[i])
    return size, lowest


@compiled
def shifted_scores(
    weights: FloatArray,
    intercepts: FloatArray,
    used: NDArray[np.int64],
    columns: FloatArray,
    first: int,
    lo: NDArray[np.int64],
    hi: NDArray[np.int64],
    offsets: NDArray[np.int64],
    shifted: FloatArray,
    best: NDArray[np.int8],
) -> None:
    """``ensemble.learner_probabilities`` up to its exp: sₖ − maxₖ sₖ of learner i at chunk
    ticks lo[i] .. hi[i] (stream column ``first`` + t). The top class (0 there, exp 1) goes to
    ``best`` (η, chunk), the other two classes in order to ``shifted`` (2, buffer)."""
    scores = np.empty((N_CLASSES, max(1, int((hi - lo).max()))))
    for i in range(weights.shape[0]):
        m = hi[i] - lo[i]
        if m <= 0:
            continue
        for k in range(N_CLASSES):
            scores[k, :m] = intercepts[i, k]
        for j in used:
            x = columns[j, first + lo[i] : first + hi[i]]
            for k in range(N_CLASSES):
                w = weights[i, k, j]
                row = scores[k]
                for t in range(m):
                    row[t] = row[t] + w * x[t]
        at = offsets[i]
        for t in range(m):
            s0 = scores[0, t]
            s1 = scores[1, t]
            s2 = scores[2, t]
            top = s0 if (s0 >= s1 or math.isnan(s0)) else s1  # np.maximum: NaN wins
            top = top if (top >= s2 or math.isnan(top)) else s2
            k = 0 if s0 == top else (1 if s1 == top else 2)
            best[i, lo[i] + t] = k if top - top == 0.0 else NOT_FINITE
            shifted[0, at + t] = (s1 if k == 0 else s0) - top
            shifted[1, at + t] = (s1 if k == 2 else s2) - top


@_inlined
def _slide(source: FloatArray, target: FloatArray, span: int, old: float, new: float) -> None:
    """Sorted window ``source[1 : span + 1]`` (padded by −inf, +inf) with one ``old`` value
    replaced by ``new``, sorted, into ``target``: one pass without data-dependent branches
    inside, so it vectorises (no NaN here; the values are ≥ +0)."""
    if new > old:  # the values between old and new move down one place
        for j in range(1, span + 1):
            here = source[j]
            target[j] = here if here < old else min(source[j + 1], max(here, new))
    else:  # the values between new and old move up one place
        for j in range(1, span + 1):
            here = source[j]
            before = source[j - 1]
            target[j] = here if (here < new) | (before >= old) else max(before, new)


@compiled
def _median_sorted(window: FloatArray, size: int, first: int) -> float:
    """``np.median`` of the sorted ``window[first : first + size]``: the middle value, or the
    mean (a + b) / 2 of the middle two."""
    half = size >> 1
    if size & 1:
        return float(window[first + half])
    return float((window[first + half - 1] + window[first + half]) / 2.0)


@compiled
def _moving_median_slow(
    values: FloatArray, base: int, offset: int, lo: int, hi: int, span: int, out: FloatArray
) -> None:
    """As ``moving_median``, by insertion into a growing window; NaNs are counted and kept out
    of the sorted window (any NaN in the window makes the median NaN, as ``np.median``)."""
    window = np.empty(span)
    size = 0
    nans = 0
    start = max(base, offset + lo - span + 1)
    for index in range(start, offset + hi):
        value = values[index]
        leaving = index - span
        if leaving >= start:
            old = values[leaving]
            if math.isnan(old):
                nans -= 1
            else:  # take one ``old`` out
                j = 0
                while window[j] != old:
                    j += 1
                for m in range(j, size - 1):
                    window[m] = window[m + 1]
                size -= 1
        if math.isnan(value):
            nans += 1
        else:
            j = size
            while j > 0 and window[j - 1] > value:
                window[j] = window[j - 1]
                j -= 1
            window[j] = value
            size += 1
        if index >= offset + lo:
            out[index - offset] = math.nan if nans else _median_sorted(window, size, 0)


@compiled
def _moving_median(
    values: FloatArray,
    base: int,
    offset: int,
    lo: int,
    hi: int,
    span: int,
    out: FloatArray,
    windows: FloatArray,
    resume: bool,
) -> bool:
    """``out[t]`` = median of ``values[max(base, offset + t − span + 1) .. offset + t]`` for t
    in lo .. hi: the trailing window, shorter at the start of the stream.

    ``windows`` (2, span + 2) are the padded sorted windows the full-window path slides
    between; ``resume``: ``windows[0]`` already holds tick lo − 1's. Returns whether it holds
    tick hi − 1's on return (not after a NaN or a window that was never full).
    """
    for index in range(max(base, offset + lo - span), offset + hi):
        if math.isnan(values[index]):
            _moving_median_slow(values, base, offset, lo, hi, span, out)
            return False
    full = min(hi, max(lo, base + span - offset))  # from here on a full window slides
    if lo < full:
        _moving_median_slow(values, base, offset, lo, full, span, out)
    if full >= hi:
        return False
    one = windows[0]
    other = windows[1]
    if not (resume and full == lo):
        one[0] = other[0] = -math.inf
        one[span + 1] = other[span + 1] = math.inf
        one[1 : span + 1] = np.sort(values[offset + full - span : offset + full])
    # Each step writes the other window: no copy, no view per tick.
    t = full
    while t < hi:
        _slide(one, other, span, values[offset + t - span], values[offset + t])
        out[t] = _median_sorted(other, span, 1)
        t += 1
        if t == hi:
            one[:] = other
            break
        _slide(other, one, span, values[offset + t - span], values[offset + t])
        out[t] = _median_sorted(one, span, 1)
        t += 1
    return True


@compiled
def normalise_and_filter(
    exponentials: FloatArray,
    best: NDArray[np.int8],
    lo: NDArray[np.int64],
    hi: NDArray[np.int64],
    offsets: NDArray[np.int64],
    history: FloatArray,
    base: int,
    offset: int,
    span: int,
    chunk_start: int,
    windows: FloatArray,
    window_ticks: NDArray[np.int64],
    filtered: FloatArray,
    log_arguments: FloatArray,
) -> None:
    """Raw Φ = exp / Σ exp into ``history`` (η, 3, offset + t), its moving median into
    ``filtered`` (η, 3, chunk), and for the entropy the filtered values into ``log_arguments``
    (3, buffer), with 1 (log 1 = 0, so the term is 0·Φ̂ as ``ensemble.entropy`` has it) where
    a value is not > 0.

    ``windows`` (η, 3, 2, span + 2) keep each series' sorted window between calls, valid for
    the stream tick ``window_ticks[i]`` (−1: none): a range that goes on from there slides on
    instead of sorting anew.
    """
    for i in range(history.shape[0]):
        if hi[i] <= lo[i]:
            continue
        at = offsets[i] - lo[i]
        for t in range(lo[i], hi[i]):
            k = best[i, t]
            a = exponentials[0, at + t]
            b = exponentials[1, at + t]
            e0 = 1.0 if k == 0 else a
            e1 = 1.0 if k == 1 else (a if k == 0 else b)
            e2 = 1.0 if k == 2 else b
            if k == NOT_FINITE:
                e0 = math.nan
            total = e0 + e1 + e2
            history[i, 0, offset + t] = e0 / total
            history[i, 1, offset + t] = e1 / total
            history[i, 2, offset + t] = e2 / total
        resume = window_ticks[i] == chunk_start + lo[i] - 1
        kept = True
        for k in range(N_CLASSES):
            kept &= _moving_median(
                history[i, k], base, offset, lo[i], hi[i], span, filtered[i, k],
                windows[i, k], resume,
            )  # fmt: skip
            for t in range(lo[i], hi[i]):
                value = filtered[i, k, t]
                log_arguments[k, at + t] = value if value > 0 else 1.0
        window_ticks[i] = chunk_start + hi[i] - 1 if kept else -1


@compiled
def fill_entropies(
    filtered: FloatArray,
    logarithms: FloatArray,
    lo: NDArray[np.int64],
    hi: NDArray[np.int64],
    offsets: NDArray[np.int64],
    entropies: FloatArray,
) -> None:
    """Eⁱ = −Σ Φ̂ⁱ log₃ Φ̂ⁱ into ``entropies`` (η, chunk), ``ensemble.entropy``'s operations."""
    for i in range(filtered.shape[0]):
        at = offsets[i] - lo[i]
        for t in range(lo[i], hi[i]):
            total = logarithms[0, at + t] * filtered[i, 0, t]
            total = total + logarithms[1, at + t] * filtered[i, 1, t]
            total = total + logarithms[2, at + t] * filtered[i, 2, t]
            entropies[i, t] = -total / _LN3


@_inlined
def _class_argmax(p0: float, p1: float, p2: float) -> int:
    """``ensemble.class_argmax`` of one probability vector, without branches."""
    first = (p0 >= p1) & (p0 >= p2)
    return 0 if first else (1 if p1 >= p2 else 2)


SCAN_BLOCK = 256  # ticks summarised at once: the work past a full pool is thrown away


@_inlined
def _summarise(
    filtered: FloatArray,
    entropies: FloatArray,
    first: int,
    m: int,
    first_tick: int,
    settings: FloatArray,
    thresholds: FloatArray,
    adapt: bool,
    ensemble_out: FloatArray,
    decided: NDArray[np.int64],
    agreed: NDArray[np.int64],
    additions: NDArray[np.int64],
) -> None:
    """What chunk ticks first .. first + m give on their own, learner by learner in order (the
    loops over t vectorise): the corrected ensemble Φ̄ into ``ensemble_out`` as
    ``ensemble.combine`` computes it, the class that passes its threshold or ``NO_LABEL``
    into ``decided``, and (``adapt``) the oracle's agreed label or ``NO_LABEL`` into
    ``agreed`` with the number of unconfident learners into ``additions``."""
    eta = filtered.shape[0]
    correction, confident, unconfident = settings[0], settings[1], settings[2]
    selected = np.zeros(m, dtype=np.int64)
    for i in range(eta):
        for t in range(m):
            selected[t] += entropies[i, first + t] < correction
    combined = np.zeros((N_CLASSES, m))
    for i in range(eta):
        for k in range(N_CLASSES):
            for t in range(m):
                take = (selected[t] == 0) | (entropies[i, first + t] < correction)
                combined[k, t] = combined[k, t] + (filtered[i, k, first + t] if take else 0.0)
    for t in range(m):
        p0 = combined[0, t] / eta
        p1 = combined[1, t] / eta
        p2 = combined[2, t] / eta
        ensemble_out[0, first_tick + first + t] = p0
        ensemble_out[1, first_tick + first + t] = p1
        ensemble_out[2, first_tick + first + t] = p2
        c = _class_argmax(p0, p1, p2)
        chosen = p0 if c == 0 else (p1 if c == 1 else p2)
        decided[t] = c if chosen > thresholds[c] else NO_LABEL
    if not adapt:
        return
    lowest = np.full(m, N_CLASSES, dtype=np.int64)
    highest = np.full(m, -1, dtype=np.int64)
    additions[:m] = 0
    for i in range(eta):
        for t in range(m):
            u = first + t
            vote = _class_argmax(filtered[i, 0, u], filtered[i, 1, u], filtered[i, 2, u])
            sure = entropies[i, u] < confident
            lowest[t] = min(lowest[t], vote if sure else N_CLASSES)
            highest[t] = max(highest[t], vote if sure else -1)
            additions[t] += entropies[i, u] > unconfident
    for t in range(m):
        agreed[t] = lowest[t] if (highest[t] >= 0) & (lowest[t] == highest[t]) else NO_LABEL


@compiled
def scan_ticks(
    filtered: FloatArray,
    entropies: FloatArray,
    position: int,
    limit: int,
    first_tick: int,
    settings: FloatArray,
    thresholds: FloatArray,
    adapt: bool,
    state: NDArray[np.int64],
    pool_ticks: NDArray[np.int64],
    pool_labels: NDArray[np.int64],
    pool_counts: NDArray[np.int64],
    intents: NDArray[np.int8],
    commands: NDArray[np.int8],
    ensemble_out: FloatArray,
    entropies_out: FloatArray,
) -> int:
    """Chunk ticks ``position`` .. ``limit`` in order: ensemble correction, thresholds with
    hold-previous, motor command and (``adapt``) the oracle's labels into the pool, stopping
    after the tick that fills it. Returns the ticks consumed.

    ``settings`` = (correction, confident, unconfident entropy, pool size); ``state`` =
    (intent, command, pooled), updated in place; outputs at ``first_tick`` + t.
    """
    eta = filtered.shape[0]
    unconfident, pool_size = settings[2], settings[3]
    block = min(SCAN_BLOCK, max(1, limit - position))
    decided = np.empty(block, dtype=np.int64)
    agreed = np.empty(block, dtype=np.int64)
    additions = np.empty(block, dtype=np.int64)
    labelled = np.empty(limit - position, dtype=np.int64)  # chunk ticks the oracle labels
    labels = np.empty(limit - position, dtype=np.int64)
    n_labelled = 0
    intent, command, pooled = state[0], state[1], state[2]
    end = limit
    start = position
    while start < end:
        m = min(block, end - start)
        _summarise(
            filtered, entropies, start, m, first_tick, settings, thresholds, adapt,
            ensemble_out, decided, agreed, additions,
        )  # fmt: skip
        for t in range(m):
            tick = first_tick + start + t
            if decided[t] != NO_LABEL:
                intent = decided[t]
            if intent == 1:
                command = 1
            elif intent == 2:
                command = 0
            intents[tick] = intent
            commands[tick] = command
            if adapt and agreed[t] != NO_LABEL:
                labelled[n_labelled] = start + t
                labels[n_labelled] = agreed[t]
                n_labelled += 1
                pooled += additions[t]
                if pooled >= pool_size:
                    end = start + t + 1
                    break
        start += m
    # Each learner pools its unconfident ticks, in tick order.
    for i in range(eta):
        count = pool_counts[i]
        for n in range(n_labelled):
            u = labelled[n]
            pool_ticks[i, count] = first_tick + u  # written always, kept if unconfident
            pool_labels[i, count] = labels[n]
            count += entropies[i, u] > unconfident
        pool_counts[i] = count
    for i in range(eta):
        for u in range(position, end):
            entropies_out[i, first_tick + u] = entropies[i, u]
    state[0] = intent
    state[1] = command
    state[2] = pooled
    return end - position


def moving_median(values: FloatArray, span: int, first: int = 0) -> FloatArray:
    """Trailing median of each row of ``values`` (s, n) over ``span`` samples (fewer at the
    start), as ``np.median`` computes it; columns before ``first`` are left NaN, but the
    windows from ``first`` on still reach back before it (how the engine resumes)."""
    rows = np.ascontiguousarray(values, dtype=np.float64).reshape(-1, values.shape[-1])
    out = np.full(rows.shape, np.nan)
    windows = np.empty((2, span + 2))
    for row, result in zip(rows, out, strict=True):
        _moving_median(row, 0, 0, first, rows.shape[1], span, result, windows, False)
    return out.reshape(values.shape)
