"""Statistics over seeds for the experiments: per-arm mean +- std, paired per-seed differences with a verdict,
and a bar figure. An arm's values are one number per seed, {seed: value}; two arms compared are paired by seed.

A difference counts only when both hold: every seed moves the same way with the mean difference beyond its
standard deviation over seeds (the sign rule), and a two-sided paired t-test over the seeds gives p < ALPHA
(its 95 % interval of the mean difference excludes 0); otherwise it is reported as no difference. The sign rule
alone is about t > 1.7 at 3 seeds (p ~ 0.23): a 3-seed finding of it reversed at 5 seeds.
"""

from __future__ import annotations

import math
import textwrap
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Mapping, Sequence


def mean_std(values: Sequence[float]) -> tuple[float, float]:
    """Mean and sample standard deviation (ddof 1; 0 for one value)."""
    n = len(values)
    if n == 0:
        raise ValueError("no values")
    mean = sum(values) / n
    std = math.sqrt(sum((v - mean) ** 2 for v in values) / (n - 1)) if n > 1 else 0.0
    return mean, std


def fmt_mean_std(values: Sequence[float], digits: int = 1) -> str:
    """'mean +- std' of `values` (sample std, 0 for one value) with `digits` decimals."""
    mean, std = mean_std(values)
    return f"{mean:.{digits}f} +- {std:.{digits}f}"


def fmt_per_seed(values: Sequence[float], digits: int = 1) -> str:
    """'v0 / v1 / ...' in seed order."""
    return " / ".join(f"{v:.{digits}f}" for v in values)


ALPHA = 0.05  # the paired t-test's level
# paired()'s rule, stated in the reports
VERDICT_RULE = ("A difference counts when every seed moves the same way, the mean exceeds its std, and a paired "
                f"t-test over the seeds gives p < {ALPHA} (95 % CI excluding 0); else no difference.")


def t_interval(differences: Sequence[float], level: float = 0.95) -> tuple[float, float, float]:
    """Two-sided one-sample t-test of the mean of `differences` against 0: (p, CI low, CI high) at `level`;
    (1, -inf, inf) with fewer than 2 values, (0, mean, mean) when all are equal and non-zero."""
    from scipy import stats

    n = len(differences)
    if n < 2:
        return 1.0, -math.inf, math.inf
    mean, std = mean_std(differences)
    if std == 0:
        return (1.0 if mean == 0 else 0.0), mean, mean
    sem = std / math.sqrt(n)
    p = float(2 * stats.t.sf(abs(mean) / sem, n - 1))
    half = float(stats.t.ppf(0.5 + level / 2, n - 1)) * sem
    return p, mean - half, mean + half


@dataclass
class Paired:
    """`a` - `b` per seed of one metric (MPJPE in mm: negative means `a` has the lower error)."""

    a: str
    b: str
    differences: dict[int, float]
    mean: float
    std: float
    verdict: str  # "lower", "higher" (a's value against b's) or "no difference"
    p: float = 1.0  # paired t-test over the seeds (t_interval)
    ci: tuple[float, float] = (-math.inf, math.inf)  # its 95 % interval of the mean difference
    metric: str = "MPJPE"
    unit: str = "mm"
    digits: int = 1

    def line(self) -> str:
        f = self.digits
        per_seed = " / ".join(f"{d:+.{f}f}" for d in self.differences.values())  # signed, unlike fmt_per_seed
        what = {"lower": f"{self.a} lower than {self.b}", "higher": f"{self.a} higher than {self.b}",
                "no difference": f"no difference between {self.a} and {self.b}"}[self.verdict]
        unit = f" {self.unit}" if self.unit else ""
        test = f"t-test p = {self.p:.3f}, 95 % CI [{self.ci[0]:+.{f}f}, {self.ci[1]:+.{f}f}]"
        return f"{self.metric}: {what}: {self.mean:+.{f}f} +- {self.std:.{f}f}{unit} (per seed {per_seed}; {test})"

    def as_dict(self) -> dict:
        return {**asdict(self), "differences": {str(k): v for k, v in self.differences.items()}}


def paired(a: str, b: str, arms: Mapping[str, Mapping[int, float]], **metric) -> Paired:
    """Per-seed differences arms[a] - arms[b] over the seeds both have, and the verdict (module docstring).
    `metric`: Paired's metric / unit / digits for another measure than MPJPE in mm."""
    seeds = sorted(set(arms[a]) & set(arms[b]))
    if not seeds:
        raise ValueError(f"arms {a!r} and {b!r} share no seed")
    diffs = {s: arms[a][s] - arms[b][s] for s in seeds}
    mean, std = mean_std(list(diffs.values()))
    same_sign = all(d < 0 for d in diffs.values()) or all(d > 0 for d in diffs.values())
    p, low, high = t_interval(list(diffs.values()))
    verdict = "no difference"
    if len(seeds) > 1 and same_sign and abs(mean) > std and p < ALPHA:
        verdict = "lower" if mean < 0 else "higher"
    return Paired(a, b, diffs, mean, std, verdict, p, (low, high), **metric)


def bar_figure(path: Path, arms: Mapping[str, Mapping[int, float]], title: str, ylabel: str = "MPJPE (mm)") -> Path:
    """Horizontal bars (mean, +- std whiskers) with each seed's value as a dot, one row per arm; a PNG."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(arms)
    fig, ax = plt.subplots(figsize=(8, 0.45 * len(names) + 1.2))
    for i, name in enumerate(names):
        values = list(arms[name].values())
        mean, std = mean_std(values)
        ax.barh(i, mean, xerr=std, color="#8fb3d9", capsize=3)
        ax.plot(values, [i] * len(values), "k.", markersize=5)
    ax.set_yticks(range(len(names)), names, fontsize=8)
    ax.invert_yaxis()
    ax.set_xlabel(ylabel)
    fig.suptitle(textwrap.fill(title, 110), fontsize=8)  # centred on the figure: long row labels push the axes right
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
