"""Paired statistics for the report: is a difference between two methods larger than the spread over tasks?

The report's averages are means of per-category means over the paired drag tasks (``report.py``), so the
difference of two methods' averages is the mean of per-category mean differences d_c. Its standard error treats
the categories as strata, se^2 = sum_c s_c^2 / n_c / C^2 (s_c the sample standard deviation of the per-task
differences in category c), and its confidence interval uses Student's t with the Welch-Satterthwaite degrees of
freedom. With one category it is the paired t-test. A sign test (exact binomial, ties left out) counts tasks
without assuming a distribution; McNemar's exact test does the same for a paired yes/no outcome (reached).

Only the standard library: the Student-t CDF comes from the regularised incomplete beta function (its continued
fraction, evaluated with the modified Lentz method), the quantile from bisection on the CDF.
"""

from __future__ import annotations

import math

__all__ = ["binomial_two_sided", "paired_difference", "student_t_cdf", "student_t_ppf"]


def _betacf(a: float, b: float, x: float) -> float:
    """The continued fraction of the incomplete beta function I_x(a, b) (modified Lentz)."""
    tiny, eps = 1e-300, 1e-15
    qab, qap, qam = a + b, a + 1.0, a - 1.0
    c, d = 1.0, 1.0 - qab * x / qap
    d = 1.0 / (d if abs(d) > tiny else tiny)
    h = d
    for m in range(1, 400):
        m2 = 2 * m
        aa = m * (b - m) * x / ((qam + m2) * (a + m2))
        d = 1.0 + aa * d
        d = 1.0 / (d if abs(d) > tiny else tiny)
        c = 1.0 + aa / c
        c = c if abs(c) > tiny else tiny
        h *= d * c
        aa = -(a + m) * (qab + m) * x / ((a + m2) * (qap + m2))
        d = 1.0 + aa * d
        d = 1.0 / (d if abs(d) > tiny else tiny)
        c = 1.0 + aa / c
        c = c if abs(c) > tiny else tiny
        delta = d * c
        h *= delta
        if abs(delta - 1.0) < eps:
            break
    return h


def _betainc(a: float, b: float, x: float) -> float:
    """The regularised incomplete beta function I_x(a, b) for a, b > 0 and 0 <= x <= 1."""
    if x <= 0.0:
        return 0.0
    if x >= 1.0:
        return 1.0
    ln_front = math.lgamma(a + b) - math.lgamma(a) - math.lgamma(b) + a * math.log(x) + b * math.log1p(-x)
    if x < (a + 1.0) / (a + b + 2.0):
        return math.exp(ln_front) * _betacf(a, b, x) / a
    return 1.0 - math.exp(ln_front) * _betacf(b, a, 1.0 - x) / b


_NORMAL_DF = 1e7  # above this many degrees of freedom the t CDF is the normal one to about 1e-8


def _t_tail(x: float, df: float) -> float:
    """P(T > x) for x >= 0."""
    if df > _NORMAL_DF:
        return 0.5 * math.erfc(x / math.sqrt(2.0))
    return 0.5 * _betainc(0.5 * df, 0.5, df / (df + x * x))


def student_t_cdf(t: float, df: float) -> float:
    """P(T <= t) for Student's t with ``df`` > 0 degrees of freedom (not necessarily an integer)."""
    if not df > 0:
        raise ValueError(f"student_t_cdf: df must be > 0, got {df}")
    if math.isinf(t):
        return 1.0 if t > 0 else 0.0
    tail = _t_tail(abs(t), df)
    return 1.0 - tail if t >= 0 else tail


def student_t_ppf(q: float, df: float) -> float:
    """The ``q`` quantile (0 < q < 1) of Student's t with ``df`` > 0 degrees of freedom: bisection on the tail
    probability min(q, 1 - q), so that small q keep their precision."""
    if not 0.0 < q < 1.0:
        raise ValueError(f"student_t_ppf: q must be in (0, 1), got {q}")
    if not df > 0:
        raise ValueError(f"student_t_ppf: df must be > 0, got {df}")
    if q == 0.5:
        return 0.0
    p = q if q < 0.5 else 1.0 - q
    lo, hi = 0.0, 1.0
    while _t_tail(hi, df) > p:
        lo, hi = hi, hi * 2.0
        if hi > 1e300:
            return math.copysign(math.inf, q - 0.5)
    for _ in range(2000):
        # halve the bracket; a wide one (heavy tails) is halved in log scale
        mid = 0.5 * (lo + hi) if hi < 4.0 * max(lo, 1.0) else math.sqrt(max(lo, 1.0) * hi)
        if _t_tail(mid, df) > p:
            lo = mid
        else:
            hi = mid
        if hi - lo <= 1e-13 * hi:
            break
    x = 0.5 * (lo + hi)
    return x if q > 0.5 else -x


def binomial_two_sided(k: int, n: int) -> float:
    """Exact two-sided p-value of k successes in n fair trials (the sign test; McNemar's exact test on the
    discordant pairs): twice the smaller tail, at most 1."""
    if not 0 <= k <= n:
        raise ValueError(f"binomial_two_sided: need 0 <= k <= n, got k={k}, n={n}")
    if n == 0:
        return 1.0
    k = min(k, n - k)
    tail = sum(math.comb(n, i) for i in range(k + 1)) / (1 << n)  # exact integers, one rounding
    return min(1.0, 2.0 * tail)


def paired_difference(diffs: dict, *, higher_is_better: bool, level: float = 0.95) -> dict | None:
    """Summary of paired differences (method B - method A; one value per unit: a task, or a shape's mean over its
    tasks) grouped by category, ``{cat: [d, ...]}``.

    Returns None without any difference, else a dict: ``mean`` (mean over categories of the per-category mean
    difference: the difference of the report's averages), ``n`` values, ``better`` / ``worse`` / ``ties`` (values
    where B is better / worse than A, given ``higher_is_better``), ``p_sign`` (exact sign test, ties left out),
    and where every category has at least two values and they are not constant within every category, ``se``,
    ``df``, ``lo`` / ``hi`` (the ``level`` confidence interval of ``mean``) and ``p_t`` (two-sided t-test of mean
    0); otherwise those are None. Non-finite differences raise ValueError."""
    groups = {c: [float(v) for v in vs] for c, vs in diffs.items() if len(vs)}
    if not groups:
        return None
    bad = [c for c, vs in groups.items() if not all(math.isfinite(v) for v in vs)]
    if bad:
        raise ValueError(f"paired_difference: non-finite differences in {', '.join(map(str, bad))}")
    C = len(groups)
    means = {c: sum(vs) / len(vs) for c, vs in groups.items()}
    mean = sum(means.values()) / C
    allv = [v for vs in groups.values() for v in vs]
    better = sum((v > 0) if higher_is_better else (v < 0) for v in allv)
    ties = sum(v == 0 for v in allv)
    worse = len(allv) - better - ties
    out = {"mean": mean, "n": len(allv), "better": better, "worse": worse, "ties": ties,
           "p_sign": binomial_two_sided(better, better + worse), "se": None, "df": None, "lo": None, "hi": None,
           "p_t": None}
    if any(len(vs) < 2 for vs in groups.values()):
        return out
    w = {c: sum((v - means[c]) ** 2 for v in vs) / (len(vs) - 1) / len(vs) for c, vs in groups.items()}
    var = sum(w.values()) / C ** 2
    if not var > 0:
        return out
    top = max(w.values())
    u = {c: wc / top for c, wc in w.items()}  # scaled, so that the squares below cannot underflow
    df = sum(u.values()) ** 2 / sum(uc ** 2 / (len(groups[c]) - 1) for c, uc in u.items() if uc > 0)
    se = math.sqrt(var)
    half = student_t_ppf(0.5 + level / 2.0, df) * se
    t = mean / se
    out.update(se=se, df=df, lo=mean - half, hi=mean + half, p_t=min(1.0, 2.0 * student_t_cdf(-abs(t), df)))
    return out
