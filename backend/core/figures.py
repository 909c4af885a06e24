"""Table 5.1's figures from the per-iteration metrics of a fixed-reward run (thesis 5.7).

One definition shared by the training result (`backend.learn.training.
fixed_reward_evaluation`), the experiment report (`backend.store.reports`) and the CLI, so
the three cannot drift. Plain Python over metric rows (dicts with `return_max` /
`return_mean`), so it sits in the core, below both the learning code and the store.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any


def fixed_reward_figure(rows: Sequence[Mapping[str, Any]]) -> float | None:
    """Thesis Table 5.1, per run: the mean over the iterations of each iteration's maximum
    true (task) return, the best training episode of its batch ("the average maximum returns
    from the original reward function over 10 training iterations"); the report averages it
    over a variant's runs (every source run × policy seed)."""
    best = [r["return_max"] for r in rows if r.get("return_max") is not None]
    return sum(best) / len(best) if best else None


def best_mean_return(rows: Sequence[Mapping[str, Any]]) -> float | None:
    """The other reading of the thesis's sentence, shown beside the figure: the maximum over
    the iterations of the batch's mean true return (what the whole policy reached, not its
    luckiest episode)."""
    returns = [r["return_mean"] for r in rows if r.get("return_mean") is not None]
    return max(returns) if returns else None
